name: moving-obstacle
description: >
  paper-1's scene with a rover (a sphere of radius 0.8 m) driving at 0.46 m/s across the
  way the guide plans round the sphere. About 6 s in, the guide sees the rover will meet
  its reference within 5 s and replans from where the team is, in the background: the
  kinematic reference of the new way is taken a second or two later, the optimised one
  when IPOPT has it (docs/guide.md).
notes: >
  Everything else as paper-1 (coopmpc show paper-1), but 90 s long: the new way is
  longer. Run it with coopmpc run examples/moving-obstacle.yaml --solver rti.
gravity: [0.0, 0.0, -9.81]
task: [x, y, z, phi]
theta_max: 1.3
object:
  mass: 0.4
  inertia: [0.0333, 0.0333, 0.0005]
  body: {center: [0, 0, 0], semi_axes: [0.15, 0.15, 0.6]}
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
    body: {frame: base, center: [0, -0.8, 0.6], semi_axes: [0.4, 1.3, 1.0]}
    grasp: {xyz: [0, 0, -0.5]}
    q0: [0.0, 0.0, 0.785398163397, 0.785398163397]
    q_des: [10.0, 12.207106781187, 0.785398163397, 0.785398163397]
    bounds: &bounds1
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
    q_des: [10.0, 7.792893218813, -0.785398163397, -0.785398163397]
    bounds: &bounds2
      q_lower: [null, null, -1.520796326795, -1.520796326795]
      q_upper: [null, null, -0.05, 1.520796326795]
      qdot_max: [1.0, 1.0, 1.0, 1.0]
      u_max: [10, 10, 10, 10]
    det_min: 1.0e-3
obstacles:
  - {name: sphere, center: [5, 5, 1], semi_axes: [2, 2, 2]}
  - {name: rover, center: [9.5, -3.0, 1.0], semi_axes: [0.8, 0.8, 0.8], velocity: [-0.35, 0.3, 0.0]}
object_pose0: [0.0, -2.207106781187, 0.907106781187, 1.570796326795]
object_pose_des: [10.0, 10.0, 0.907106781187, 1.570796326795]
controller:
  h: 0.1
  horizon: 0.3
  duration: 90
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  weights: {Q: 10, R: 2, P: riccati, input_cost: offset}
  guide: {}              # plan, track, and replan when the rover crosses the way (docs/guide.md)
