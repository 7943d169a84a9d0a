name: ground-4-3d
description: >
  Four ground vehicles with 3-DOF arms move a 1.2 m x 0.8 m x 0.4 m box with full 6-DOF
  motion through a field of five random ellipsoidal obstacles (seed 2): from
  [0, 0, 0.65, 0, 0, 0] to [11, 6, 0.9, 0.08, -0.1, pi/3] (12.5 m, up 0.25 m, turned 60 deg,
  rolled and pitched); h = 0.1 s, T_p = 0.3 s, 35 s.
notes: >
  Geometry: each vehicle is a 0.6 m x 0.44 m x 0.4 m cart (10 kg, planar base x, y, psi) carrying
  at [0.2, 0, 0.5] m an arm of shoulder pitch and elbow pitch (both about the base's -y axis, so
  positive raises the arm; upper arm 0.6 m, 1 kg; forearm 0.25 m, 0.5 kg) and a wrist roll about
  the forearm axis (gripper 0.3 kg, tool point 0.1 m beyond the wrist). With the forearm
  horizontal the three joints give height, pitch and roll, the base x, y, psi the rest: the 6x6
  agent Jacobian is regular unless the upper arm or the forearm is vertical; det(J J^T) is 0.34 at
  the start and 0.10 to 0.27 at the goal (about 0.36 cos^2(shoulder)), det_min = 0.01 (shoulder
  near 1.4 rad). The box (3 kg, 1.2 x 0.8 x 0.4 m, bounding ellipsoid sqrt(3) times its half
  sizes, which contains it) is grasped at the middles of its four side faces, each agent facing
  the box from outside. Each agent's bounding ellipsoid (base frame, centre [0.16, 0, 0.48], semi-
  axes 0.96 x 0.31 x 0.80 m) is the least-volume axis-aligned one holding the cart above its
  wheels (z >= 0.1 m) and the arm up to the wrist for shoulder 0 to 1.1 rad and forearm pitch -0.3
  to 0.3 rad; the gripper lies inside the box's ellipsoid. The agents' ellipsoids are 0.66 m apart
  at the start and 0.34 m at the goal (exact distance). Holding the box at rest needs the minimum-
  norm wrench fz = 20.1 N per agent (no moment), 40 % of the bound |f| <= 50 N, |m| <= 20 N m.
  Joint bounds: shoulder (-0.3, 1.3), elbow (-2.0, 0.5), wrist (-1.0, 1.0) rad; joint speeds 1 m/s
  and 1 rad/s. Goal: 12.5 m away, 0.25 m higher, turned by 60 deg, rolled 0.08 rad and pitched
  -0.1 rad. Obstacles (make_obstacles.py, seed 2, first accepted draw is draw 13): draws of five
  from np.random.default_rng(2); each centre uniform in the band between start and goal (along-
  track U(0.2, 0.8) x 12.5 m, cross-track U(-3.5, 3.5) m), semi-axes U(0.3, 0.8) m, yaw U(-pi/2,
  pi/2), standing on the floor (centre z = z semi-axis). A draw is rejected if a footprint comes
  within 3.1 m of the box centre at the start or goal (the team fits in a disc of 2.6 m), two
  footprints are closer than 0.5 m, no path exists in the corridor for a disc of 2.4 m around the
  box centre (every way through blocked), or the straight line does not pass within 2.4 m of any
  obstacle (nothing to steer around). Weights: Q is 1 on the object's pose and velocity, 5 on the
  arm joints and 0 on the base coordinates, R = 0.02 (inputs of tens of N), P the Riccati matrix.
  With Q = 1 on every state the Riccati P couples the position error with roll and pitch (the
  bases' inertia couples translation and tilt), and the box rolled by up to 0.5 rad on the way,
  driving the shoulders to their bounds; weighting the arm joints keeps the arms near their goal
  posture and the tilt within about 0.2 rad. Cost as in paper-1/2: u - u_des in the running cost,
  Riccati P. Controller: h = 0.1 s, T_p = 0.3 s (0.4 s also converges, at about 25 % more time per
  solve), 2 RK4 substeps, barrier gamma 0.1, backoff 0.02, exact collision rows (the default). On
  the way the team raises the box (shoulders up to their bound 1.3 rad) to pull its bases in and
  narrow its footprint between the obstacles; the tightest exact clearances are about 0.02 m
  (agent4 / obstacle2) and 0.1 m between agents. The generated C code of the constraint Jacobian
  is about 12 MB (gcc -O3 takes some minutes on the first run); a solve takes 10 to 20 IPOPT
  iterations of about 50 ms.
gravity: [0.0, 0.0, -9.81]
task: [x, y, z, phi, theta, psi]
theta_max: 1.3
object:
  mass: 3.0
  inertia: [0.2, 0.4, 0.52]
  body: {center: [0, 0, 0], semi_axes: [1.039230484541, 0.692820323028, 0.346410161514]}
agents:
  - name: agent1
    base: &base {dofs: [x, y, psi], mass: 10.0, inertia: [0.3, 0.4, 0.46], mount: {xyz: [0.2, 0, 0.5]}}
    arm: &arm
      joints:
        - name: shoulder
          type: revolute
          axis: [0, -1, 0]
          origin: {xyz: [0, 0, 0]}
          link: {mass: 1.0, com: [0.3, 0, 0], inertia: [0.001, 0.03, 0.03]}
        - name: elbow
          type: revolute
          axis: [0, -1, 0]
          origin: {xyz: [0.6, 0, 0]}
          link: {mass: 0.5, com: [0.125, 0, 0], inertia: [0.0005, 0.0026, 0.0026]}
        - name: wrist
          type: revolute
          axis: [1, 0, 0]
          origin: {xyz: [0.25, 0, 0]}
          link: {mass: 0.3, com: [0.05, 0, 0], inertia: [0.001, 0.001, 0.001]}
      tool: {xyz: [0.1, 0, 0]}
    body: &body {frame: base, center: [0.16, 0.0, 0.48], semi_axes: [0.96, 0.31, 0.8]}
    grasp: {xyz: [-0.6, 0, 0]}   # -x face, facing +x
    q0: [-1.73094750193, 0.0, 0.0, 0.252680255142, -0.252680255142, 0.0]
    q_des: [10.1631440746, 4.55461453262, 1.04597267117, 0.498723684306, -0.379476053199, -0.0465718565406]
    bounds: &bounds
      q_lower: [null, null, null, -0.3, -2.0, -1.0]
      q_upper: [null, null, null, 1.3, 0.5, 1.0]
      qdot_max: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      u_max: [50, 50, 50, 20, 20, 20]
    det_min: 0.01
  - name: agent2
    base: *base
    arm: *arm
    body: *body
    grasp: {xyz: [0, -0.4, 0], euler: [0, 0, 1.570796326795]}   # -y face, facing +y
    q0: [0.0, -1.53094750193, 1.57079632679, 0.252680255142, -0.252680255142, 0.0]
    q_des: [12.1755768207, 5.3106282269, 2.61122461475, 0.810232086216, -0.856472972338, -0.119375842878]
    bounds: *bounds
    det_min: 0.01
  - name: agent3
    base: *base
    arm: *arm
    body: *body
    grasp: {xyz: [0.6, 0, 0], euler: [0, 0, 3.14159265359]}   # +x face, facing -x
    q0: [1.73094750193, 0.0, 3.14159265359, 0.252680255142, -0.252680255142, 0.0]
    q_des: [11.7287434248, 7.25865770159, 4.18756532476, 1.02560532676, -1.14485295786, 0.0465718565406]
    bounds: *bounds
    det_min: 0.01
  - name: agent4
    base: *base
    arm: *arm
    body: *body
    grasp: {xyz: [0, 0.4, 0], euler: [0, 0, -1.570796326795]}   # +y face, facing -y
    q0: [0.0, 1.53094750193, -1.57079632679, 0.252680255142, -0.252680255142, 0.0]
    q_des: [9.77063325839, 6.72091480159, -0.530368038837, 0.654655693144, -0.608414807022, 0.119375842878]
    bounds: *bounds
    det_min: 0.01
obstacles:  # make_obstacles.py 2: seed 2: draw 13 accepted
  - {name: obstacle1, center: [8.972, 2.517, 0.623], semi_axes: [0.702, 0.609, 0.623], euler: [0, 0, 0.5722]}
  - {name: obstacle2, center: [5.862, 6.235, 0.382], semi_axes: [0.760, 0.428, 0.382], euler: [0, 0, 1.2452]}
  - {name: obstacle3, center: [4.477, 0.225, 0.722], semi_axes: [0.703, 0.783, 0.722], euler: [0, 0, 0.0526]}
  - {name: obstacle4, center: [3.041, 5.554, 0.306], semi_axes: [0.668, 0.615, 0.306], euler: [0, 0, -0.9576]}
  - {name: obstacle5, center: [0.925, 3.750, 0.591], semi_axes: [0.418, 0.386, 0.591], euler: [0, 0, -0.9327]}
object_pose0: [0.0, 0.0, 0.65, 0.0, 0.0, 0.0]
object_pose_des: [11.0, 6.0, 0.9, 0.08, -0.1, 1.047197551197]
controller:
  h: 0.1
  horizon: 0.3
  duration: 35
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  weights:
    # Q: object pose, object velocity, then per agent [base x, y, psi, shoulder, elbow, wrist]
    Q: [1, 1, 1, 1, 1, 1,  1, 1, 1, 1, 1, 1,  0, 0, 0, 5, 5, 5,  0, 0, 0, 5, 5, 5,  0, 0, 0, 5, 5, 5,  0, 0, 0, 5, 5, 5]
    R: 0.02
    P: riccati
    input_cost: offset
  solver: ipopt
