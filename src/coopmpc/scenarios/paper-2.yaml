name: paper-2
description: >
  Scenario 2 of the paper: three ground vehicles with 2-DOF arms carry a plate from
  [0, -2.2071, 0.9071, pi/2] to [5, -2.2071, 0.9071, pi/2] with no obstacle;
  h = 0.1 s, T_p = 0.5 s, 100 s, Q = 0.5 I, R = 0.5 I, |u_ij| <= 10.
notes: >
  Geometry as in paper-1; agents 1 and 3 grasp the same side of the plate at x offsets
  +0.5 and -0.5 m, agent 2 the other side. The paper lists the bounds of agents 1 and
  2 only; agent 3 mirrors agent 1. Our choices: bases 5 kg, links 0.1 kg, plate 0.6 kg
  (1 m x 1 m); the minimum-norm holding wrench needs |u_ij| <= 3.4. Agents 1 and 3 are
  held exactly 1.0 m apart by the grasp, so the bounding ellipsoids are 0.8 m wide
  (semi-axis 0.4 along x): the conservative inter-agent condition for two aligned
  ellipsoids of equal shape is exact, and leaves a 0.2 m margin. Cost and terminal
  ingredient as in paper-1: u - u_des in the running cost, Riccati P.
gravity: [0.0, 0.0, -9.81]
task: [x, y, z, phi]
theta_max: 1.3
object:
  mass: 0.6
  inertia: [0.05, 0.1, 0.05]
  body: {center: [0, 0, 0], semi_axes: [0.75, 0.15, 0.75]}
agents:
  - name: agent1
    base: &base {dofs: [x, y], mass: 5.0, inertia: [0.2, 0.2, 0.2]}
    arm: &arm
      joints:
        - name: a1
          type: revolute
          axis: [1, 0, 0]
          origin: {xyz: [0, 0, 0.2]}
          link: &rod {mass: 0.1, com: [0, 0, 0.5], inertia: [0.008333, 0.008333, 0.00001]}
        - name: a2
          type: revolute
          axis: [1, 0, 0]
          origin: {xyz: [0, 0, 1.0]}
          link: *rod
      tool: {xyz: [0, 0, 1.0]}
    body: &body_minus_y {frame: base, center: [0, -0.8, 0.6], semi_axes: [0.4, 1.3, 1.0]}
    grasp: {xyz: [0.5, 0, -0.5]}
    q0: [0.5, 0.0, 0.785398163397, 0.785398163397]
    q_des: [5.5, 0.0, 0.785398163397, 0.785398163397]
    bounds: &bounds_pos
      q_lower: [null, null, 0.05, -1.520796326795]
      q_upper: [null, null, 1.520796326795, 1.520796326795]
      qdot_max: [1.0, 1.0, 1.0, 1.0]
      u_max: [10, 10, 10, 10]
    det_min: 1.0e-3
  - name: agent2
    base: *base
    arm: *arm
    body: {frame: base, center: [0, 0.8, 0.6], semi_axes: [0.4, 1.3, 1.0]}
    grasp: {xyz: [0, 0, 0.5], euler: [3.141592653590, 0, 0]}
    q0: [0.0, -4.414213562373, -0.785398163397, -0.785398163397]
    q_des: [5.0, -4.414213562373, -0.785398163397, -0.785398163397]
    bounds:
      q_lower: [null, null, -1.520796326795, -1.520796326795]
      q_upper: [null, null, -0.05, 1.520796326795]
      qdot_max: [1.0, 1.0, 1.0, 1.0]
      u_max: [10, 10, 10, 10]
    det_min: 1.0e-3
  - name: agent3
    base: *base
    arm: *arm
    body: *body_minus_y
    grasp: {xyz: [-0.5, 0, -0.5]}
    q0: [-0.5, 0.0, 0.785398163397, 0.785398163397]
    q_des: [4.5, 0.0, 0.785398163397, 0.785398163397]
    bounds: *bounds_pos
    det_min: 1.0e-3
obstacles: []
object_pose0: [0.0, -2.207106781187, 0.907106781187, 1.570796326795]
object_pose_des: [5.0, -2.207106781187, 0.907106781187, 1.570796326795]
controller:
  h: 0.1
  horizon: 0.5
  duration: 100
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  weights: {Q: 0.5, R: 0.5, P: riccati, input_cost: offset}
