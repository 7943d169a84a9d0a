name: paper-1
description: >
  Scenario 1 of the paper: two ground vehicles with 2-DOF arms carry a bar around a
  spherical obstacle (centre [5, 5, 1], radius 2) from [0, -2.2071, 0.9071, pi/2] to
  [10, 10, 0.9071, pi/2]; h = 0.1 s, T_p = 0.3 s, 80 s, Q = 10 I, R = 2 I, |u_ij| <= 10.
notes: >
  Geometry from the paper's printed states (shared notes): l1 = l2 = 1 m, shoulder
  height 0.2 m, angles from the vertical, object centre 0.5 m beyond each end-effector.
  Our choices (the paper gives none): base 5 kg (a light planar cart), links 0.1 kg
  thin rods, object 0.4 kg bar 1 m long. With these the minimum-norm holding wrench
  needs |u_ij| <= 3.5, about a third of the bound |u_ij| <= 10 (at most half, leaving
  room to accelerate); with 1 kg links and a 1 kg object holding alone would need
  more than twice the bound. epsilon = 0.05 rad
  for the joint bounds, det(J J^T) >= 1e-3 (sin^2 a1 >= 1e-3, a1 >= 0.032 rad), joint
  speeds 1 m/s (bases) and 1 rad/s (arms). Bounding ellipsoids: each agent's is fixed
  to its base, centred 0.8 m towards its arm and 0.6 m up, semi-axes 0.4 (x), 1.3 (y),
  1.0 (z) m: it holds the base, the arm in its working range and the end-effector;
  the bar's is 0.15 x 0.15 x 0.6 m along the bar. Cost: the running cost penalises
  u - u_des (u_des the minimum-norm holding wrench at the goal) instead of the paper's
  u, which would make the object settle below its goal; P is the Riccati matrix of
  the system linearised at the goal (in minimal coordinates), the terminal cost the
  paper's Theorem 1 asks for. No terminal-set constraint: at T_p = 0.3 s the terminal
  set cannot be reached from the start. 'paper-1-as-printed' keeps the paper's cost.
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
object_pose0: [0.0, -2.207106781187, 0.907106781187, 1.570796326795]
object_pose_des: [10.0, 10.0, 0.907106781187, 1.570796326795]
controller:
  h: 0.1
  horizon: 0.3
  duration: 80
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  weights: {Q: 10, R: 2, P: riccati, input_cost: offset}
