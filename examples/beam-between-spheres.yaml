name: beam-between-spheres
description: >
  A scene of one's own: paper-2's three agents carry a 2.5 m beam (its long axis along
  the direction of travel) to a goal 10 m away, past two spheres of radius 0.7 m that
  stand beside the straight path, 0.5 m and 0.4 m clear of the team's bodies at the
  start (one on each side, at x = 4 and x = 7). With hard state constraints this scene
  made the controller collapse; it is here to show what the softened OCP, the braking
  fallback and the diagnosis do (docs/safety.md).
notes: >
  Everything else as paper-2. The beam weighs 0.6 kg like paper-2's plate; its inertia
  is a thin rod's.
gravity: [0.0, 0.0, -9.81]
task: [x, y, z, phi]
theta_max: 1.3
object:
  mass: 0.6
  inertia: [0.0056, 0.3125, 0.3125]
  body: {center: [0, 0, 0], semi_axes: [1.25, 0.15, 0.15]}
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
    q_des: auto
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
    q_des: auto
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
    q_des: auto
    bounds: *bounds_pos
    det_min: 1.0e-3
obstacles:
  - {name: sphere-left, center: [4.0, 1.7, 0.6], semi_axes: [0.7, 0.7, 0.7]}
  - {name: sphere-right, center: [7.0, -6.01, 0.6], semi_axes: [0.7, 0.7, 0.7]}
object_pose0: [0.0, -2.207106781187, 0.907106781187, 1.570796326795]
object_pose_des: [10.0, -2.207106781187, 0.907106781187, 1.570796326795]
controller:
  h: 0.1
  horizon: 0.5
  duration: 100
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  weights: {Q: 0.5, R: 0.5, P: riccati, input_cost: offset}
