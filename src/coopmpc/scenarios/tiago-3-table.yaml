name: tiago-3-table
description: 'Three TIAGo mobile manipulators (planar base x, y, psi + torso lift + 7-DOF arm: 11 joints for 6 task coordinates,
  redundant) carry an oval 1.2 x 0.8 m table top (8 kg) at 0.75 m height past a pillar and through a corridor between two
  wall-like ellipsoids, from [0, 0, 0.75, 0, 0, 0] to [6, 0, 0.75, 0, 0, pi/2] (a quarter turn about the vertical); full 6-DOF
  object, h = 0.1 s, T_p = 0.3 s.'
notes: 'Robots: tiago_no_hand.urdf of example-robot-data, chain base_footprint -> arm_tool_link (base_link 28.3 kg, torso_fixed_link
  14.0 kg, torso_lift_link 6.9 kg and the arm links, 65 kg per robot in the chain; wheels, casters and head are not on the
  chain and are not modelled); mass null takes the massless base_footprint as the base body. Tool frame: the hand_grasping_frame
  of TIAGo''s hand (tiago.urdf), 0.15 m ahead of arm_tool_link; the hand itself is not in tiago_no_hand and carries no mass
  here. Grasps: on the rim of the table top at ellipse angles 180, 60 and -60 deg (120 deg apart: tiago1 at the -x end, tiago2
  and tiago3 on the long sides); each gripper points horizontally across the table (tool x along the robot''s heading) with
  its x axis rolled 90 deg, so that the fingers close vertically on the edge. q0: the arm posture (torso 0.264 m, arm [1.034,
  -0.438, -1.413, 1.1, 0.84, 0.72, -1.066]) puts the grasp frame 0.9 m ahead of the base centre at 0.75 m height; it was chosen
  by maximising the smallest distance to the URDF joint limits (>= 25 % of each range) and polished by System.inverse_kinematics.
  q_des: the configuration the redundancy resolution actually reaches at the goal (the final joints of a closed-loop run,
  moved onto the exact goal pose by System.inverse_kinematics; repeated once, as the path depends a little on q_des; within
  0.1 rad of the rigid-formation posture, base headings 0.09 rad behind it). q_des matters through u_des = holding_wrench(x_des),
  which depends on the arm posture: with the rigid-formation q_des the holding moments at the reached posture differ from
  u_des by 0.25 N m, and the input cost held the table 0.033 rad short of the goal heading (tuning run3); with q_des from
  run3 the final heading error was 0.0096 rad, from run4 it converges. Redundancy: resolution weights [1, 1, 1] on the base,
  1000 on the torso (0.07 m/s) and 100 on the arm joints, so the bases carry the planar motion and the arm only adjusts; integrating
  the resolution along the straight path start -> goal moves the arm joints by < 0.05 rad (the null-space motion is not controlled).
  det(J J^T) (6x11) is 20.3 at q0 and q_des, det_min 1.0. Holding wrench (minimum norm, System.holding_wrench) at start and
  goal: |fz| 129-141 N, |m| <= 12.9 N m per robot (arm weight as seen through the resolution, plus 1/3 of the table), so u_max
  = [100, 100, 300, 30, 30, 30] (fz 2.1x, moments 2.3x). Bounds: URDF joint limits and speeds; base speeds 0.6 m/s and 1 rad/s,
  base coordinates unbounded. Bodies: one sphere-like ellipsoid per robot on its base frame (semi-axes 0.42, 0.42, 0.9 at
  0.65 m height: the 0.54 m base and the torso up to 1.5 m; the arm reaches out of it towards the table, whose rim is 0.48
  m ahead of the body); equal axes in x and y make the robot-robot condition exact (aligned equal ellipsoids). Table body:
  the oval top itself (0.6, 0.4, 0.05). Obstacles: a pillar (r 0.45 m) left of the corridor entrance, which tiago2 must pass,
  and two walls (3.2 x 0.8 m footprint) whose inner faces are 3.9 m apart; the team''s widest extent (3.33 m, at psi = 0)
  fits, so the team passes at any heading but has to shift sideways with it. Weights: Q is zero on all 33 joint entries (the
  redundant joints have no unique goal); 1 on x, y and 2 on their rates, 3 on psi and 2 on its rate, 1000 on z and 5000 on
  phi, theta (100 / 300 on their rates) to keep the table level: the Riccati terminal cost couples psi with tilt and height
  (arm gravity moments turn with the heading), and with smaller weights the MPC tilts the table by up to 4 deg near the pillar.
  R 0.02 on forces, 0.002 on moments (the holding moments turn by 90 deg with the table while u_des is the goal''s). Solver:
  IPOPT with tol 1e-6 (1e-8 costs 50 % more iterations) and compile: false: with three 11-joint agents the generated constraint Jacobian
  is tens of MB of C (gcc would take tens of minutes on the first run); the virtual machine solves in 2-5 s per step.'
gravity: [0.0, 0.0, -9.81]
task: [x, y, z, phi, theta, psi]
theta_max: 1.3
object:
  mass: 8.0
  inertia: [0.26, 0.58, 0.832]
  body:
    center: [0, 0, 0]
    semi_axes: [0.6, 0.4, 0.05]
agents:
- name: tiago1
  base:
    dofs: [x, y, psi]
    mass: null
  arm:
    urdf: package://tiago_description/robots/tiago_no_hand.urdf
    root: base_footprint
    tip: arm_tool_link
    tool:
      xyz: [0.15, 0.02, 0.0]
  body:
    frame: base
    center: [0.0, 0.0, 0.65]
    semi_axes: [0.42, 0.42, 0.9]
  grasp:
    xyz: [-0.6, 0.0, 0.0]
    euler: [1.570796326795, 0.0, -0.0]
  q0: [-1.499988112, -0.000216855, 0.000110555, 0.26417588, 1.0341309, -0.437789933, -1.41314814, 1.100271282, 0.839900434,
    0.719871792, -1.06585861]
  q_des: [5.955191908, -1.494574123, 1.47687237, 0.260118936, 1.055103764, -0.429539051, -1.404128158, 1.133997609, 0.817690324,
    0.683111565, -1.052243862]
  resolution: [1, 1, 1, 1000, 100, 100, 100, 100, 100, 100, 100]
  bounds:
    q_lower: [null, null, null, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    q_upper: [null, null, null, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    qdot_max: [0.6, 0.6, 1.0, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    u_max: [100, 100, 300, 30, 30, 30]
  det_min: 1.0
- name: tiago2
  base:
    dofs: [x, y, psi]
    mass: null
  arm:
    urdf: package://tiago_description/robots/tiago_no_hand.urdf
    root: base_footprint
    tip: arm_tool_link
    tool:
      xyz: [0.15, 0.02, 0.0]
  body:
    frame: base
    center: [0.0, 0.0, 0.65]
    semi_axes: [0.42, 0.42, 0.9]
  grasp:
    xyz: [0.3, 0.34641, 0.0]
    euler: [0.785398163397, -1.570796326795, -0.785398163397]
  q0: [0.299783144, 1.246398118, -1.570685768, 0.264175875, 1.034130906, -0.437789921, -1.413148147, 1.100271263, 0.839900444,
    0.719871778, -1.065858609]
  q_des: [4.753083435, 0.302474242, -0.015442431, 0.26361278, 1.048008658, -0.436758403, -1.413802756, 1.099982669, 0.839826734,
    0.71737259, -1.065657688]
  resolution: [1, 1, 1, 1000, 100, 100, 100, 100, 100, 100, 100]
  bounds:
    q_lower: [null, null, null, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    q_upper: [null, null, null, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    qdot_max: [0.6, 0.6, 1.0, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    u_max: [100, 100, 300, 30, 30, 30]
  det_min: 1.0
- name: tiago3
  base:
    dofs: [x, y, psi]
    mass: null
  arm:
    urdf: package://tiago_description/robots/tiago_no_hand.urdf
    root: base_footprint
    tip: arm_tool_link
    tool:
      xyz: [0.15, 0.02, 0.0]
  body:
    frame: base
    center: [0.0, 0.0, 0.65]
    semi_axes: [0.42, 0.42, 0.9]
  grasp:
    xyz: [0.3, -0.34641, 0.0]
    euler: [0.785398163397, 1.570796326795, 0.785398163397]
  q0: [0.300216856, -1.246398118, 1.570906886, 0.264175875, 1.034130906, -0.437789921, -1.413148147, 1.100271263, 0.839900444,
    0.719871778, -1.065858609]
  q_des: [7.239177112, 0.259895335, 3.054093178, 0.262258944, 1.051945938, -0.434742104, -1.402094009, 1.139054677, 0.817809184,
    0.69301314, -1.055987797]
  resolution: [1, 1, 1, 1000, 100, 100, 100, 100, 100, 100, 100]
  bounds:
    q_lower: [null, null, null, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    q_upper: [null, null, null, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    qdot_max: [0.6, 0.6, 1.0, urdf, urdf, urdf, urdf, urdf, urdf, urdf, urdf]
    u_max: [100, 100, 300, 30, 30, 30]
  det_min: 1.0
obstacles:
- name: wall_left
  center: [3.2, 2.35, 0.75]
  semi_axes: [1.6, 0.4, 1.0]
- name: wall_right
  center: [3.2, -2.35, 0.75]
  semi_axes: [1.6, 0.4, 1.0]
- name: pillar
  center: [1.0, 2.0, 0.75]
  semi_axes: [0.45, 0.45, 1.2]
object_pose0: [0.0, 0.0, 0.75, 0.0, 0.0, 0.0]
object_pose_des: [6.0, 0.0, 0.75, 0.0, 0.0, 1.570796326795]
controller:
  h: 0.1
  horizon: 0.3
  duration: 60
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  solver: ipopt
  solver_options: {compile: false, ipopt.tol: 1.0e-06}
  weights:
    Q: [1, 1, 1000, 5000, 5000, 3, 2, 2, 100, 300, 300, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
      0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    R: [0.02, 0.02, 0.02, 0.002, 0.002, 0.002, 0.02, 0.02, 0.02, 0.002, 0.002, 0.002, 0.02, 0.02, 0.02, 0.002, 0.002, 0.002]
    P: riccati
    input_cost: offset
