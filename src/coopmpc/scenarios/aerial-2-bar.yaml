name: aerial-2-bar
description: >
  Two fully actuated hexarotors with 5-DOF arms (example-robot-data hextilt_flying_arm_5
  on a 6-DOF floating base: 11 joint coordinates each, redundant for the 6-DOF task) carry
  a 1.8 m, 0.8 kg bar from [0, 0, 1.0] (level) over a wall-like ellipsoid (top at z = 1.6)
  to [4, 0, 1.8], pitched by theta = 30 deg; h = 0.1 s, T_p = 0.4 s, 20 s.
notes: >
  Agents: base mass, centre of mass and inertia from the URDF root link (hextilt__base_link,
  1.02 kg), arm links from the URDF (0.67 kg in all); each agent weighs 1.69 kg. The grippers
  (URDF tip flying_arm_5__gripper, no extra tool offset) grasp the bar from above, 0.8 m either
  side of its centre and 0.05 m above its axis; grasp Euler angles [pi, 0, pi/2] make the
  straight hanging arm (all arm joints 0) point the gripper down with the base level.
  Redundancy resolution: joint weights [1, 1, 1] (base translations), [0.5, 0.5, 0.5] (base
  Euler angles) and 20 on the five arm joints, so that the drones fly and tilt with the bar
  and the arms only adjust: along the path the arm joints stay within 0.06 rad of 0 (limits
  +-1.67 rad from the URDF) and the bases pitch to 0.41 rad at the goal (0.57 at most in the
  transient). The inertia-weighted resolution (the default) is unusable here: the light arm
  does most of the motion, a straight-line transfer drives joint 3 to -2.2 rad (beyond its
  limit) and the base pitch to -1.53 rad (Euler singularity). q_des is the configuration the
  closed loop reaches at the goal through this resolution (the null-space motion is not
  controlled, so the joints have no unique goal; Q is zero on all joints), refined by inverse
  kinematics; q_des only sets u_des and the linearisation of the Riccati P. theta_max = 0.7
  rad bounds the object pitch (goal 0.524, transient overshoot 0.62) and the bases' pitch.
  det(J J^T) of the 6x11 Jacobians is about 16-17 over the motion (the 6-DOF base alone spans
  the task), det_min = 1. Holding wrench (minimum norm): fz 20.4 N per agent at the start,
  19.6 / 21.3 N at the goal, my -1.18 N m at the goal; u_max = [20, 20, 50] N and [4, 4, 4]
  N m (2.4x the holding force, 3.4x the holding moment). Speeds: bases 1 m/s and 1 rad/s
  (the translation bounds are active in the transfer), arm joints 2 rad/s (the URDF speed
  limit 10000 is meaningless). Base z >= 0.5 m. Bodies: an ellipsoid 0.8 x 0.8 x 0.6 m fixed
  to each base, 0.1 m below its origin (the 0.5 m hexarotor, propellers and the 0.35 m arm
  down to the gripper); the bar's 0.95 x 0.06 x 0.06 m. The wall is 0.5 m thick, 3 m wide:
  the straight path of the bar goes through it, so the team climbs over it (the pitched bar
  passes about 0.4 m above it). Cost: Q = 5 on positions, 100 on angles (with smaller angle
  weights the short horizon trades attitude for speed: the team pitches and yaws the bar to
  move the object faster than the base speed bounds allow), 2 / 5 on linear / angular
  velocities, 0 on joints; R = 0.05 on forces, 0.5 on moments; P Riccati. IPOPT options:
  tolerance 1e-6 (acceptable 1e-4 with constraint violation 1e-6) and an L-BFGS history of 40
  cut the IPOPT iterations per solve from 80-100 to 15-30; the exact Hessian costs 10 s per
  evaluation here.
gravity: [0.0, 0.0, -9.81]
task: [x, y, z, phi, theta, psi]
theta_max: 0.7
object:
  mass: 0.8
  inertia: [0.0004, 0.216, 0.216]
  body: {center: [0, 0, 0], semi_axes: [0.95, 0.06, 0.06]}
agents:
  - name: drone1
    base: &base {dofs: [x, y, z, phi, theta, psi], mass: null}
    arm: &arm
      urdf: "package://hextilt_description/urdf/hextilt_flying_arm_5.urdf"
      root: hextilt__base_link
      tip: flying_arm_5__gripper
    body: &body {frame: base, center: [0, 0, -0.1], semi_axes: [0.4, 0.4, 0.3]}
    grasp: {xyz: [0.8, 0, 0.05], euler: [3.141592653590, 0, 1.570796326795]}
    q0: [0.799761, -0.011544, 1.402617, -0.001475, 0.00003, 0.000004, -0.000017, 0.000014, 0.000032, -0.001479, -0.000004]
    q_des: [4.874399, -0.011859, 1.758902, -0.000330, 0.411817, -0.001648, -0.018916, -0.040413, -0.052454, -0.000106, -0.001810]
    bounds: &bounds
      q_lower: [null, null, 0.5, null, null, null, urdf, urdf, urdf, urdf, urdf]
      q_upper: [null, null, null, null, null, null, urdf, urdf, urdf, urdf, urdf]
      qdot_max: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0]
      u_max: [20, 20, 50, 4, 4, 4]
    det_min: 1.0
    resolution: &res [1, 1, 1, 0.5, 0.5, 0.5, 20, 20, 20, 20, 20]
  - name: drone2
    base: *base
    arm: *arm
    body: *body
    grasp: {xyz: [-0.8, 0, 0.05], euler: [3.141592653590, 0, 1.570796326795]}
    q0: [-0.800239, -0.011544, 1.402617, -0.001475, 0.00003, 0.000004, -0.000017, 0.000014, 0.000032, -0.001479, -0.000004]
    q_des: [3.488698, -0.011982, 2.558923, 0.000188, 0.411510, -0.001927, -0.018952, -0.040535, -0.052601, 0.000375, -0.001828]
    bounds: *bounds
    det_min: 1.0
    resolution: *res
obstacles:
  - {name: wall, center: [2.0, 0, 0.6], semi_axes: [0.25, 1.5, 1.0]}
object_pose0: [0, 0, 1.0, 0, 0, 0]
object_pose_des: [4.0, 0, 1.8, 0, 0.523598775598, 0]
controller:
  h: 0.1
  horizon: 0.4
  duration: 20
  rk_substeps: 2
  input_set: box
  collision_decay: 0.1
  backoff: 0.02
  solver: ipopt
  weights:
    # state [x_O (6), v_O (6), q (22)]: zeros on all joints (redundant: no unique joint goal)
    Q: [5, 5, 5, 100, 100, 100, 2, 2, 2, 5, 5, 5,
        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    R: [0.05, 0.05, 0.05, 0.5, 0.5, 0.5, 0.05, 0.05, 0.05, 0.5, 0.5, 0.5]
    P: riccati
    input_cost: offset
  solver_options:
    ipopt.tol: 1.0e-6
    ipopt.acceptable_tol: 1.0e-4
    ipopt.acceptable_iter: 3
    ipopt.acceptable_constr_viol_tol: 1.0e-6
    ipopt.limited_memory_max_history: 40
