name: cluttered
description: >
  paper-1's team in a scene of the random-scene study (benchmarks/random_scenes.py, scene
  6): two spheres beside the straight way to a goal 10.5 m off. The paper's regulation
  noses the team into the gap between them, which its bodies cannot pass, and stops it
  9.5 m short; the global guide (controller.guide) plans the way round and the team
  arrives (docs/guide.md).
notes: >
  Everything else as paper-1 (coopmpc show paper-1); the joints at the goal by inverse
  kinematics. Run it with coopmpc run examples/cluttered.yaml --solver rti; to see it
  without the guide, set guide: null and run it again.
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
    q_des: auto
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
    q_des: auto
    bounds: &bounds2
      q_lower: [null, null, -1.520796326795, -1.520796326795]
      q_upper: [null, null, -0.05, 1.520796326795]
      qdot_max: [1.0, 1.0, 1.0, 1.0]
      u_max: [10, 10, 10, 10]
    det_min: 1.0e-3
obstacles:
  - {name: sphere1, center: [8.138, -3.73, 1.0], semi_axes: [1.81, 1.81, 1.81]}
  - {name: sphere2, center: [2.586, -2.78, 1.0], semi_axes: [1.316, 1.316, 1.316]}
object_pose0: [0.0, -2.207106781187, 0.907106781187, 1.570796326795]
object_pose_des: [10.514, -1.362, 0.907106781187, 1.570796326795]
controller:
  h: 0.1
  horizon: 0.3
  duration: 80
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  weights: {Q: 10, R: 2, P: riccati, input_cost: offset}
  guide: {}              # plan a way round, track it (docs/guide.md#how-it-works-coopmpcguide)
