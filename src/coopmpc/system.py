"""The coupled closed-chain system of N agents rigidly grasping one object (section 3.1.3).

State ``x = [x_O, v_O, q]`` and input ``u = [u_1 .. u_N]`` of eq. (main_system).
The object's task coordinates are a selection of ``[x, y, z, phi, theta, psi]``
(velocities ``[vx, vy, vz, wx, wy, wz]``): the full 6-DOF case selects all six, the
paper's planar scenarios select ``[x, y, z, phi]``. Every quantity is computed in
6-D and then restricted by the selection matrix S, so both cases share one code path.
A selection is exact when the unselected coordinates stay zero: any subset of
translations with no, one, or all three rotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from coopmpc.geometry import (
    ellipsoid_in_frame,
    euler_to_rotation,
    rotation_error,
    rotation_to_euler,
    skew,
)
from coopmpc.object import (
    OBJECT_PARAMETERS,
    Body,
    RigidObject,
    object_dynamics,
    object_ellipsoid,
    object_energy,
    object_representation_jacobian,
)
from coopmpc.robots import (
    MOUNT,
    Chain,
    forward_kinematics,
    geometric_jacobian,
    inverse_dynamics,
    joint_space_dynamics,
    potential_energy,
    resolved_rates,
    task_space_dynamics,
    time_derivative,
)

POSE_COORDS = ("x", "y", "z", "phi", "theta", "psi")
#: Options of the model functions that the OCP calls (see ``System.f``).
CALL_DERIVATIVES = {"jac_penalty": 0}
VELOCITY_COORDS = ("vx", "vy", "vz", "wx", "wy", "wz")


@dataclass(frozen=True)
class Agent:
    """One robotic agent: its kinematic chain and bounding ellipsoid A_i(q_i).

    ``resolution`` resolves the redundancy of an agent with more joints than task
    coordinates (ignored for a square Jacobian): ``"inertia"`` for the paper's
    dynamically consistent inverse (W = B_i), or joint weights (diagonal W: joints
    with smaller weights move more), see :func:`robots.resolved_rates`.
    """

    name: str
    chain: Chain
    body: Body
    resolution: str | tuple[float, ...] = "inertia"

    def resolution_weight(self, B: ca.SX) -> ca.SX | np.ndarray:
        """W of the redundancy resolution, given the joint-space inertia B_i."""
        return B if self.resolution == "inertia" else np.diag(np.asarray(self.resolution, float))


@dataclass(frozen=True)
class Grasp:
    """Pose of the end-effector frame E_i in the object frame O (constant: rigid grasp)."""

    xyz: tuple[float, float, float]
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def rotation(self) -> np.ndarray:
        """R^O_{E_i}."""
        return np.array(euler_to_rotation(ca.DM(self.euler)))


def selection_matrix(task: tuple[str, ...]) -> np.ndarray:
    """S (m x 6) picking the task coordinates out of [x, y, z, phi, theta, psi]."""
    unknown = [c for c in task if c not in POSE_COORDS]
    if unknown:
        raise ValueError(f"task coordinates {unknown} unknown; choose from {list(POSE_COORDS)}")
    if [c for c in POSE_COORDS if c in task] != list(task):
        raise ValueError(f"task coordinates {list(task)} must follow the order {list(POSE_COORDS)}")
    n_rot = sum(c in task for c in POSE_COORDS[3:])
    if n_rot == 2:
        raise ValueError(
            f"task coordinates {list(task)} select two of three rotations: that motion is not "
            "closed under rotation; select none, one, or all of phi, theta, psi"
        )
    return np.eye(6)[[POSE_COORDS.index(c) for c in task]]


def object_to_agent_jacobian(R_E: ca.SX, d: ca.SX | np.ndarray) -> ca.SX:
    """J_{O_i}: v_i = J_{O_i} v_O (eq. object-end-effector jacobian), with p_O - p_{E_i} = -R_{E_i} d_i
    for the end-effector's rotation R_E and its grasp offset d (:func:`grasp_offset`)."""
    return ca.blockcat([[ca.DM.eye(3), skew(-R_E @ d)], [ca.DM.zeros(3, 3), ca.DM.eye(3)]])


def grasp_error(p_E: ca.SX, R_E: ca.SX, p_O: ca.SX, R_O: ca.SX, grasp: Grasp) -> ca.SX:
    """Residual of one rigid grasp (eq. coupled kinematics), zero if and only if it holds.

    Rows: position error (3), ``rotation_error`` = sin(angle) axis (3), and
    ``1 - cos(angle)`` (1), without which an end-effector turned by half a turn
    would pass too.
    """
    R_target = R_O @ ca.DM(grasp.rotation)
    return ca.vertcat(
        p_E - (p_O + R_O @ ca.DM(grasp.xyz)),
        rotation_error(R_E, R_target),
        0.5 * (3 - ca.trace(R_E @ R_target.T)),
    )


def grasp_offset(grasp: Grasp) -> np.ndarray:
    """d_i = R^O_{E_i}^T p^O_{E_i}: the grasp seen from the end-effector, p_O - p_{E_i} = -R_{E_i} d_i."""
    return grasp.rotation.T @ np.array(grasp.xyz, float)


def closed_chain_terms(agent: Agent, S: np.ndarray) -> ca.Function:
    """One agent's part of the closed chain, a function of its joints q, the object's velocity
    v_O and acceleration a, its input u and its grasp offset d (:func:`grasp_offset`).

    Outputs: ``qdot = H v_O`` (f_3, ``H = J^W J_O``), ``H``, its share ``H^T B H`` of the
    coupled inertia, and its share of the chain's equations of motion
    ``r = H^T tau(q, qdot, H a + H_dot v_O) - J_O^T u`` (Newton-Euler, with
    ``qddot = H a + H_dot v_O``; since G^T M_bar G = sum H_i^T B_i H_i etc., f_2 needs no
    task-space inverses). The grasp is an input, so agents of one kind share one function.
    """
    nq, m = agent.chain.nq, S.shape[0]
    S = ca.DM(S)
    q, v, a, u, d = (ca.SX.sym(n, k) for n, k in (("q", nq), ("v_O", m), ("a", m), ("u", m), ("grasp", 3)))
    fr = forward_kinematics(agent.chain, q)["ee"]
    J = S @ geometric_jacobian(fr, fr.p, nq)
    B = joint_space_dynamics(agent.chain, q, ca.SX.sym("qdot", nq))[0]
    J_O = S @ object_to_agent_jacobian(fr.R, d) @ S.T
    H = resolved_rates(J, J_O, agent.resolution_weight(B))
    qdot = H @ v
    qddot = H @ a + ca.jtimes(qdot, q, qdot)
    r = H.T @ inverse_dynamics(agent.chain, q, qdot, qddot) - J_O.T @ u
    return ca.Function(
        "closed_chain",
        [q, v, a, u, d],
        [qdot, H, H.T @ B @ H, r],
        ["q", "v_O", "a", "u", "grasp"],
        ["qdot", "H", "M", "r"],
    )


def closed_chain_jacobian(terms: ca.Function) -> ca.Function:
    """The derivatives of one agent's :func:`closed_chain_terms` that f's Jacobian is made of:
    ``(H^T B H, H = d qdot/d v_O, d qdot/dq, dr/dq, dr/dv_O, dr/du)`` at a given ``a``.

    Of two orders of CasADi's AD, the one with fewer operations: qdot and r differentiated
    together, or apart, where r (m rows, nq + 2m inputs) goes in reverse mode. Apart is 142,000
    operations against 161,000 for a TIAGo (11 joints); together 3,600 against 4,200 for
    paper-2's agents."""
    q, v, a, u, d = (ca.SX.sym(terms.name_in(k), terms.sparsity_in(k)) for k in range(terms.n_in()))
    qdot, H, M, r = terms(q, v, a, u, d)
    nq, m = q.shape[0], v.shape[0]
    w = ca.vertcat(q, v, u)
    together = ca.jacobian(ca.vertcat(qdot, r), w)
    orders = [(together[:nq, :nq], together[nq:, :]), (ca.jacobian(qdot, q), ca.jacobian(r, w))]
    forms = [
        ca.Function(
            "closed_chain_jacobian",
            [q, v, a, u, d],
            [M, H, qdot_q, *ca.horzsplit(r_w, [0, nq, nq + m, nq + 2 * m])],
            ["q", "v_O", "a", "u", "grasp"],
            ["M", "H", "qdot_q", "r_q", "r_v", "r_u"],
        )
        for qdot_q, r_w in orders
    ]
    return min(forms, key=lambda fn: fn.n_instructions())


def dynamics_jacobian(f1_x: ca.MX, M: ca.MX, residual_z: ca.MX, f3_z: ca.MX, nx: int) -> ca.MX:
    """d[f1; f2; f3]/dz of eq. (main_system), z = (x, u, theta), with f2 the object acceleration
    ``a`` that solves the closed chain's equations of motion ``residual(z, a) = M a + b(z) = 0``.

    By the implicit function theorem ``df2/dz = -M^-1 d residual/dz`` at ``a = f2``, where
    ``residual`` is the Newton-Euler inverse dynamics of the chain: no derivative of M, of its
    inverse or of the Christoffel terms is formed (1.2-1.7x fewer operations than
    differentiating f2 = M^-1 (..) itself, on the built-in teams). ``f1_x``: f1's Jacobian in
    x (it depends on nothing else); ``f3_z``: f3's in z.
    """
    m, nz = M.shape[0], residual_z.shape[1]
    # D keeps dr/dz's structure, so that f2's rows are zero where every row of dr/dz is
    Md, Dd = ca.SX.sym("M", m, m), ca.SX.sym("D", residual_z.sparsity())
    # M^-1 once, then a product: a quarter fewer operations than solving for every column of D
    acceleration = ca.Function("acceleration_jacobian", [Md, Dd], [-ca.solve(Md, ca.SX.eye(m)) @ Dd])
    return ca.vertcat(ca.horzcat(f1_x, ca.MX(m, nz - nx)), acceleration(M, residual_z), f3_z)


def grasp_matrix(object_jacobians: list[ca.SX]) -> ca.SX:
    """G = [J_{O_1}; ...; J_{O_N}] (eq. grasp matrix): lambda_O = G^T lambda_bar."""
    return ca.vertcat(*object_jacobians)


class System:
    """The coupled model: symbols, expressions and numeric CasADi functions, built once.

    Attributes holding CasADi functions (all callable on numbers or symbols):
    ``f(x, u)``, ``coupled(x) -> (M~, C~, g~, G, G_dot)``, ``energy(x)``, ``ee_pose(q)``,
    ``grasp_residual(x)``, ``bodies(x)``, ``manipulability(q)``, ``qdot(x)``,
    ``agent_terms[i](q_i, qdot_i)``.

    The object's inertial parameters theta (:data:`coopmpc.object.OBJECT_PARAMETERS`: mass,
    centre of mass, inertia) are runtime parameters: ``f_param(x, u, theta)``,
    ``coupled_param(x, theta)`` and ``energy_param(x, theta)`` take them, and ``f``,
    ``coupled`` and ``energy`` are the same functions at the nominal ``theta_nominal``
    (the object the System was built with). Everything else (the agents, the grasps, the
    bounding bodies, the task) is the structure, fixed at construction.
    """

    def __init__(
        self,
        obj: RigidObject,
        agents: list[Agent],
        grasps: list[Grasp],
        task: tuple[str, ...] = POSE_COORDS,
    ) -> None:
        if len(agents) != len(grasps):
            raise ValueError(f"{len(agents)} agents but {len(grasps)} grasps: give one grasp per agent")
        self.object = obj
        self.agents = list(agents)
        self.grasps = list(grasps)
        self.task = tuple(task)
        self.S = selection_matrix(self.task)
        m = self.m = len(self.task)
        self.n_agents = len(agents)
        self.nq_agent = [a.chain.nq for a in agents]
        for a in agents:
            if a.chain.nq < m:
                raise ValueError(
                    f"agent '{a.name}' has {a.chain.nq} joint coordinates but the object has {m} task "
                    f"coordinates {list(self.task)}: an agent needs at least as many joints as task "
                    "coordinates to follow the object"
                )
            if a.resolution != "inertia" and len(a.resolution) != a.chain.nq:
                raise ValueError(
                    f"agent '{a.name}' has {len(a.resolution)} resolution weights for {a.chain.nq} joints"
                )
        self.nq = sum(self.nq_agent)
        self.nx = 2 * m + self.nq
        self.nu = m * self.n_agents
        self.q_slices = []
        start = 0
        for n in self.nq_agent:
            self.q_slices.append(slice(start, start + n))
            start += n
        self._build()
        self._check_task_closed()

    def _check_task_closed(self, samples: int = 5) -> None:
        """Reject agents that move along unselected task coordinates (their motion would be lost)."""
        unselected = [k for k in range(6) if k not in [POSE_COORDS.index(c) for c in self.task]]
        if not unselected:
            return
        rng = np.random.default_rng(0)
        for agent in self.agents:
            q = ca.SX.sym("q", agent.chain.nq)
            fr = forward_kinematics(agent.chain, q)["ee"]
            J6 = ca.Function("J6", [q], [geometric_jacobian(fr, fr.p, agent.chain.nq)])
            for _ in range(samples):
                rows = np.array(J6(rng.uniform(-np.pi, np.pi, agent.chain.nq)))[unselected]
                if np.abs(rows).max() > 1e-9:
                    names = [VELOCITY_COORDS[k] for k in unselected]
                    raise ValueError(
                        f"agent '{agent.name}' moves its end-effector along {names}, which the task "
                        f"{list(self.task)} does not model: add those coordinates to the task"
                    )

    # ------------------------------------------------------------------ layout
    @property
    def state_names(self) -> list[str]:
        """Names of the entries of x."""
        vel = [VELOCITY_COORDS[POSE_COORDS.index(c)] for c in self.task]
        names = [f"object.{c}" for c in self.task] + [f"object.{c}" for c in vel]
        for a in self.agents:
            names += [f"{a.name}.{j}" for j in a.chain.joint_names]
        return names

    @property
    def input_names(self) -> list[str]:
        """Names of the entries of u: the task-space wrench of each agent."""
        wrench = ("fx", "fy", "fz", "mx", "my", "mz")
        return [f"{a.name}.{wrench[POSE_COORDS.index(c)]}" for a in self.agents for c in self.task]

    def split(self, x: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """(x_O, v_O, q) of a state."""
        m = self.m
        return x[:m], x[m : 2 * m], x[2 * m :]

    def full_pose(self, x_O: ca.SX) -> tuple[ca.SX, ca.SX]:
        """(p_O, eta_O) as 3-vectors, with zeros for unselected coordinates."""
        pose = ca.DM(self.S.T) @ x_O
        return pose[:3], pose[3:]

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        m, S = self.m, ca.DM(self.S)
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        theta = ca.SX.sym("theta", len(OBJECT_PARAMETERS))
        obj = self.object.symbolic(theta)
        x_O, v_O, q = self.split(x)
        p_O, eta_O = self.full_pose(x_O)
        R_O = euler_to_rotation(eta_O)
        v6 = ca.DM(self.S.T) @ v_O
        self.agent_terms = []
        for i, agent in enumerate(self.agents):
            qi, dqi = ca.SX.sym(f"q{i}", agent.chain.nq), ca.SX.sym(f"dq{i}", agent.chain.nq)
            fr = forward_kinematics(agent.chain, qi)["ee"]
            J = S @ geometric_jacobian(fr, fr.p, agent.chain.nq)
            J_dot = time_derivative(J, qi, dqi)
            B, N, g_q = joint_space_dynamics(agent.chain, qi, dqi)
            M, C, g = task_space_dynamics(J, B, N, g_q, qi, dqi, agent.resolution_weight(B))
            J_O = S @ object_to_agent_jacobian(fr.R, ca.DM(grasp_offset(self.grasps[i]))) @ S.T
            J_O_dot = time_derivative(J_O, qi, dqi)
            self.agent_terms.append(
                ca.Function(
                    f"agent_{i}",
                    [qi, dqi],
                    [J, J_dot, B, N, g_q, M, C, g, J_O, J_O_dot, fr.p, fr.R],
                    ["q", "qdot"],
                    ["J", "J_dot", "B", "N", "g_q", "M", "C", "g", "J_O", "J_O_dot", "p_E", "R_E"],
                )
            )
        # coupled terms along the state (qdot_i from f_3)
        Gs, G_dots, Ms, Cs, gs, qdots, p_Es, R_Es = [], [], [], [], [], [], [], []
        energy = 0
        M_eff, residual = 0, 0
        # one closed_chain_terms per kind of agent (the grasp is its input); f_2 from the
        # chain's residual at a = 0, its Jacobian from the residual's (dynamics_jacobian)
        kinds: dict[str, ca.Function] = {}
        self._chain_terms = []
        for agent in self.agents:
            terms = closed_chain_terms(agent, self.S)
            self._chain_terms.append(kinds.setdefault(terms.serialize(), terms))
        residuals, bodies_c, bodies_P, bodies_Q, manip, links = [], [], [], [], [], []
        for i, agent in enumerate(self.agents):
            qi = q[self.q_slices[i]]
            dqi, H, M_i, r_i = self._chain_terms[i](
                qi, v_O, ca.SX.zeros(m), u[i * m : (i + 1) * m], grasp_offset(self.grasps[i])
            )
            J, _, B, _, _, M, C, g, J_O, J_O_dot, p_E, R_E = self.agent_terms[i](qi, dqi)
            M_eff += M_i
            residual += r_i
            Gs.append(J_O)
            G_dots.append(J_O_dot)
            Ms.append(M)
            Cs.append(C)
            gs.append(g)
            qdots.append(dqi)
            p_Es.append(p_E)
            R_Es.append(R_E)
            energy += 0.5 * dqi.T @ B @ dqi + potential_energy(agent.chain, qi)
            grasp = self.grasps[i]
            residuals.append(grasp_error(p_E, R_E, p_O, R_O, grasp))
            frames = forward_kinematics(agent.chain, qi)
            names = list(frames)  # the base's own joints (its x, y, ... travel) are not links
            links.append([frames[n].p for n in names[names.index(MOUNT) if MOUNT in names else 0 :]])
            fb = frames[agent.body.frame]
            c, P = ellipsoid_in_frame(fb.p, fb.R, agent.body.center, agent.body.shape)
            bodies_c.append(c)
            bodies_P.append(P)
            bodies_Q.append(fb.R @ ca.DM(np.linalg.inv(agent.body.shape)) @ fb.R.T)
            manip.append(ca.det(J @ J.T))
        c, P = object_ellipsoid(obj, p_O, eta_O)
        bodies_c.append(c)
        bodies_P.append(P)
        bodies_Q.append(R_O @ ca.DM(np.linalg.inv(self.object.body.shape)) @ R_O.T)
        G = grasp_matrix(Gs)
        G_dot = grasp_matrix(G_dots)
        M_bar, C_bar, g_bar = ca.diagcat(*Ms), ca.diagcat(*Cs), ca.vertcat(*gs)
        M_O6, C_O6, g_O6 = object_dynamics(obj, eta_O, v6[3:])
        M_O, C_O, g_O = S @ M_O6 @ S.T, S @ C_O6 @ S.T, S @ g_O6
        M_t = M_O + G.T @ M_bar @ G  # eq. coupled terms_M
        C_t = C_O + G.T @ M_bar @ G_dot + G.T @ C_bar @ G
        g_t = g_O + G.T @ g_bar
        J_Or = S @ object_representation_jacobian(eta_O) @ S.T
        f1 = ca.solve(J_Or, v_O)
        f2 = -ca.solve(M_O + M_eff, C_O @ v_O + g_O + residual)
        f3 = ca.vertcat(*qdots)
        energy += object_energy(obj, p_O, eta_O, v6)
        self.x_sym, self.u_sym, self.theta_sym = x, u, theta
        self.theta_nominal = self.object.parameters()
        f_expr = ca.vertcat(f1, f2, f3)
        a = ca.SX.sym("a", m)
        r_O = M_O @ a + C_O @ v_O + g_O  # the object's part of the chain's residual
        object_part = ca.Function(
            "object_jacobian",
            [x, theta, a],
            [M_O, ca.jacobian(r_O, x), ca.jacobian(r_O, theta), ca.jacobian(f1, x)],
        )
        jac_f = self._jacobian_function(object_part)
        # jac_penalty 0: derivatives of calls to f (in the MX transcription) go through its one
        # Jacobian, not through forward/reverse functions for each number of directions: 13x
        # less generated code for two 11-joint agents (229 -> 17 MB for IPOPT's jac_g)
        self.f_param = ca.Function(
            "f",
            [x, u, theta],
            [f_expr],
            ["x", "u", "theta"],
            ["xdot"],
            {**CALL_DERIVATIVES, "custom_jacobian": jac_f},
        )
        self.coupled_param = ca.Function(
            "coupled", [x, theta], [M_t, C_t, g_t, G, G_dot], ["x", "theta"], ["M", "C", "g", "G", "G_dot"]
        )
        self.energy_param = ca.Function("energy", [x, theta], [energy], ["x", "theta"], ["E"])
        nominal = ca.DM(self.theta_nominal)
        f_nom, M_n, C_n, g_n, E_n = ca.substitute([f_expr, M_t, C_t, g_t, energy], [theta], [nominal])
        X, U, Theta, Xdot = (ca.MX.sym(jac_f.name_in(k), jac_f.sparsity_in(k)) for k in range(4))
        #: (x, u, theta) -> (df/dx, df/du) (:func:`dynamics_jacobian`)
        self.jacobians = ca.Function(
            "AB",
            [X, U, Theta],
            jac_f(X, U, Theta, self.f_param(X, U, Theta))[:2],
            ["x", "u", "theta"],
            ["A", "B"],
        )
        names_jac = [jac_f.name_out(k) for k in range(2)]
        jac_nom_fn = ca.Function(
            "jac_f", [X, U, Xdot], jac_f(X, U, nominal, Xdot)[:2], ["x", "u", "out_xdot"], names_jac
        )
        self.f = ca.Function(
            "f", [x, u], [f_nom], ["x", "u"], ["xdot"], {**CALL_DERIVATIVES, "custom_jacobian": jac_nom_fn}
        )
        self.coupled = ca.Function(
            "coupled", [x], [M_n, C_n, g_n, G, G_dot], ["x"], ["M", "C", "g", "G", "G_dot"]
        )
        self.energy = ca.Function("energy", [x], [E_n], ["x"], ["E"])
        self.qdot = ca.Function("qdot", [x], [f3], ["x"], ["qdot"])
        #: x' with the object not accelerating: x' = drift(x) + [0; a; 0] for the object's
        #: acceleration a (f's kinematic blocks f_1 and f_3)
        self.drift = ca.Function("drift", [x], [ca.vertcat(f1, ca.DM.zeros(m), f3)], ["x"], ["xdot"])
        self.grasp_residual = ca.Function("grasp_residual", [x], [ca.vertcat(*residuals)], ["x"], ["r"])
        ee = [ca.vertcat(p, rotation_to_euler(R)) for p, R in zip(p_Es, R_Es, strict=False)]
        self.ee_pose = ca.Function("ee_pose", [q], [ca.horzcat(*ee).T], ["q"], ["pose"])
        self.bodies = ca.Function(
            "bodies",
            [x],
            [ca.horzcat(*bodies_c).T, ca.vertcat(*bodies_P), ca.vertcat(*bodies_Q)],
            ["x"],
            ["center", "shape", "shape_inv"],
        )
        self.body_expr = (bodies_c, bodies_Q)
        self.manipulability = ca.Function("manipulability", [q], [ca.vertcat(*manip)], ["q"], ["det_JJt"])
        # every link frame's origin from the base's mount on, agent by agent in chain order, the
        # end-effector last (for drawings)
        self.link_points = ca.Function(
            "link_points", [q], [ca.horzcat(*[p for agent in links for p in agent]).T], ["q"], ["points"]
        )
        self.link_counts = [len(agent) for agent in links]
        self._ik = []
        for i, agent in enumerate(self.agents):
            qi = ca.SX.sym("q", agent.chain.nq)
            xo = ca.SX.sym("xO", m)
            pO, etaO = self.full_pose(xo)
            RO = euler_to_rotation(etaO)
            fr = forward_kinematics(agent.chain, qi)["ee"]
            r = grasp_error(fr.p, fr.R, pO, RO, self.grasps[i])
            self._ik.append(ca.Function(f"ik_{i}", [xo, qi], [r, ca.jacobian(r, qi)]))

    def _jacobian_function(self, object_part: ca.Function) -> ca.Function:
        """f's Jacobian given f's value, ``(x, u, theta, out_xdot) -> (df/dx, df/du, df/dtheta)``
        (CasADi passes a custom Jacobian the nominal outputs; :func:`dynamics_jacobian`):
        ``object_part`` ``(x, theta, a) -> (M_O, dr_O/dx, dr_O/dtheta, df_1/dx)`` and one
        :func:`closed_chain_jacobian` per kind of agent, called for each agent with its grasp,
        so that the generated code holds one agent's derivatives once per kind."""
        m, nx, nu, nq = self.m, self.nx, self.nu, self.nq
        n_theta = len(OBJECT_PARAMETERS)
        x, u, theta, xdot = (
            ca.MX.sym(n, k) for n, k in (("x", nx), ("u", nu), ("theta", n_theta), ("out_xdot", nx))
        )
        v_O, a = x[m : 2 * m], xdot[m : 2 * m]
        M, r_x, r_theta, f1_x = object_part(x, theta, a)
        kinds: dict[int, ca.Function] = {}
        r_v, r_q, r_u, f3_z = 0, [], [], []
        for i, terms in enumerate(self._chain_terms):
            if id(terms) not in kinds:
                kinds[id(terms)] = closed_chain_jacobian(terms)
            jac = kinds[id(terms)]
            s, n = self.q_slices[i], self.nq_agent[i]
            M_i, H, qdot_q, dr_q, dr_v, dr_u = jac(
                x[2 * m + s.start : 2 * m + s.stop],
                v_O,
                a,
                u[i * m : (i + 1) * m],
                grasp_offset(self.grasps[i]),
            )
            M += M_i
            r_v += dr_v
            r_q.append(dr_q)
            r_u.append(dr_u)
            f3_z.append(
                ca.horzcat(ca.MX(n, m), H, ca.MX(n, s.start), qdot_q, ca.MX(n, nq - s.stop + nu + n_theta))
            )
        residual_z = ca.horzcat(r_x + ca.horzcat(ca.MX(m, m), r_v, *r_q), *r_u, r_theta)
        jac = dynamics_jacobian(f1_x, M, residual_z, ca.vertcat(*f3_z), nx)
        return ca.Function(
            "jac_f",
            [x, u, theta, xdot],
            ca.horzsplit(jac, [0, nx, nx + nu, nx + nu + n_theta]),
            ["x", "u", "theta", "out_xdot"],
            ["jac_xdot_x", "jac_xdot_u", "jac_xdot_theta"],
        )

    # ------------------------------------------------------------------ numeric helpers
    @property
    def n_bodies(self) -> int:
        """Collision bodies: one per agent, then the object."""
        return self.n_agents + 1

    def body_names(self) -> list[str]:
        """Names of the collision bodies, agents first."""
        return [a.name for a in self.agents] + ["object"]

    def state(self, x_O: np.ndarray, v_O: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Stack x = [x_O, v_O, q]."""
        return np.concatenate([np.ravel(x_O), np.ravel(v_O), np.ravel(q)]).astype(float)

    def inverse_kinematics(
        self, x_O: np.ndarray, q_guess: np.ndarray, tol: float = 1e-12, max_iter: int = 200
    ) -> tuple[np.ndarray, float]:
        """Joints q that hold the object at pose x_O under the grasps (coupled kinematics).

        Levenberg-Marquardt on the grasp residual of each agent from ``q_guess``.
        Returns ``(q, residual_norm)``; the caller decides whether the residual is small enough.
        """
        q = np.array(q_guess, dtype=float).copy()
        worst = 0.0
        for i, fn in enumerate(self._ik):
            qi = q[self.q_slices[i]]
            lam = 1e-6
            for _ in range(max_iter):
                r, Jr = (np.array(v) for v in fn(x_O, qi))
                r = r.ravel()
                if r @ r < tol**2:
                    break
                step = np.linalg.solve(Jr.T @ Jr + lam * np.eye(len(qi)), -Jr.T @ r)
                r_new = np.array(fn(x_O, qi + step)[0]).ravel()
                if r_new @ r_new < r @ r:
                    qi, lam = qi + step, max(lam / 10, 1e-12)
                else:
                    lam *= 10
            q[self.q_slices[i]] = qi
            worst = max(worst, float(np.linalg.norm(np.array(fn(x_O, qi)[0]))))
        return q, worst

    def holding_wrench(self, x: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """u_des: the minimum-norm wrench with G^T u = g~ that holds the state at rest.

        Load sharing: of all u with G^T u = g~ (the null space of G^T is the internal
        forces), the one of least Euclidean norm, u = G (G^T G)^-1 g~. ``theta``: the
        object's inertial parameters (default: the nominal ones).
        """
        theta = self.theta_nominal if theta is None else theta
        _, _, g_t, G, _ = (np.array(v) for v in self.coupled_param(x, theta))
        return (G @ np.linalg.solve(G.T @ G, g_t)).ravel()
