"""The coupled closed-chain model of the built-in scenarios (coopmpc.system).

1. Forward kinematics of the built-in scenarios reproduce every state the paper prints
   (to its 4 decimals) and the end-effector table of the shared notes; det J_i = -l1 sin(a1).
2. B_i, M_i and M~ are symmetric positive definite; B_i_dot - 2 N_i, M_i_dot - 2 C_i and
   M~_dot - 2 C~ (M~_dot along x_dot = f(x, u)) are skew-symmetric.
3. Energy balance: d/dt energy(x) along f equals the input power (G v_O)^T u.
4. Free motion keeps the grasp rigid over 10 s of integration.
5. f's CasADi Jacobians agree with finite differences; f agrees with an independent
   derivation through each agent's joint-space Lagrangian model and the object's
   Newton-Euler equations; the holding wrench is an equilibrium input.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from helpers import (
    L1,
    L2,
    PI,
    SHOULDER,
    Case,
    assert_f_jacobian_matches_finite_differences,
    assert_skew,
    assert_spd,
    case,
    consistent_state,
    time_derivative,
)
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from coopmpc.object import object_dynamics

# The states printed in the paper's section "Simulation Results".
PRINTED = {
    "paper-1": {
        "pose0": [0, -2.2071, 0.9071, PI / 2],
        "pose_des": [10, 10, 0.9071, PI / 2],
        "q0": [[0, 0, PI / 4, PI / 4], [0, -4.4142, -PI / 4, -PI / 4]],
        "q_des": [[10, 12.2071, PI / 4, PI / 4], [10, 7.7929, -PI / 4, -PI / 4]],
    },
    "paper-2": {
        "pose0": [0, -2.2071, 0.9071, PI / 2],
        "pose_des": [5, -2.2071, 0.9071, PI / 2],
        "q0": [[0.5, 0, PI / 4, PI / 4], [0, -4.4142, -PI / 4, -PI / 4], [-0.5, 0, PI / 4, PI / 4]],
        "q_des": [[5.5, 0, PI / 4, PI / 4], [5, -4.4142, -PI / 4, -PI / 4], [4.5, 0.0, PI / 4, PI / 4]],
    },
}
PRINTED["paper-1-as-printed"] = PRINTED["paper-1"]

# The end-effector table of the shared notes (paper-scenarios.md): q_i -> p_E, phi_E.
EE_TABLE = [
    ([0, 0, PI / 4, PI / 4], [0, -1.7071, 0.9071], PI / 2),
    ([0, -4.4142, -PI / 4, -PI / 4], [0, -2.7071, 0.9071], -PI / 2),
    ([10, 12.2071, PI / 4, PI / 4], [10, 10.5, 0.9071], PI / 2),
    ([10, 7.7929, -PI / 4, -PI / 4], [10, 9.5, 0.9071], -PI / 2),
]

PAPER_TOL = 1e-4  # the paper prints 4 decimals


def rx(a: float) -> np.ndarray:
    return Rotation.from_rotvec([a, 0.0, 0.0]).as_matrix()


@pytest.fixture(scope="module")
def scenarios() -> dict:
    """Each built-in scenario, loaded (and its System built) once for this module."""
    return {name: case(name) for name in ("paper-1", "paper-2", "paper-1-as-printed")}


@pytest.fixture(scope="module", params=["paper-1", "paper-2"])
def scenario(request, scenarios):
    return scenarios[request.param]


class Derived:
    """Symbolic derivatives of a scenario's System, as numeric functions (built once per scenario)."""

    def __init__(self, system) -> None:
        x, u = system.x_sym, system.u_sym
        m = system.m
        M, C, g, G, _ = system.coupled(x)
        f = system.f(x, u)
        v_O = x[m : 2 * m]
        self.coupled_skew = ca.Function("coupled_skew", [x, u], [M, time_derivative(M, x, f) - 2 * C])
        self.power = ca.Function("power", [x, u], [ca.jtimes(system.energy(x), x, f), (G @ v_O).T @ u])
        self.jacobians = ca.Function("f_jacobians", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)])
        self.residual_rate = ca.Function("residual_rate", [x, u], [ca.jtimes(system.grasp_residual(x), x, f)])
        self.agents = []
        for i, n in enumerate(system.nq_agent):
            q, dq = ca.SX.sym("q", n), ca.SX.sym("dq", n)
            J, J_dot, B, N, _, M_i, C_i, *_ = system.agent_terms[i](q, dq)
            self.agents.append(
                ca.Function(
                    f"agent{i}",
                    [q, dq],
                    [
                        J,
                        J_dot,
                        B,
                        time_derivative(B, q, dq) - 2 * N,
                        M_i,
                        time_derivative(M_i, q, dq) - 2 * C_i,
                        time_derivative(J, q, dq),
                    ],
                )
            )


@pytest.fixture(scope="module")
def derived(scenarios) -> dict:
    cache = {}

    def get(scenario) -> Derived:
        if scenario.name not in cache:
            cache[scenario.name] = Derived(scenario.system)
        return cache[scenario.name]

    return get


def random_joints(rng: np.random.Generator, sign: float) -> np.ndarray:
    """Random q_i = [x_B, y_B, a1, a2] with a1 of the given sign, away from the singularity a1 = 0."""
    return np.array(
        [rng.uniform(-5, 5), rng.uniform(-5, 5), sign * rng.uniform(0.1, 1.5), rng.uniform(-1.5, 1.5)]
    )


def agent_sign(scenario, i: int) -> float:
    return float(np.sign(scenario.agents[i].q0[2]))


def states(scenario, rng, n: int = 5):
    """n consistent states (grasps satisfied) near the paper's start."""
    out = []
    for _ in range(n):
        x, residual = consistent_state(scenario, rng)
        assert residual < 1e-10
        out.append(x)
    return out


# ----------------------------------------------------------------------------- 1. the paper's states


@pytest.mark.parametrize("name", ["paper-1", "paper-2", "paper-1-as-printed"])
def test_scenario_files_hold_the_printed_states(scenarios, name):
    s, printed = scenarios[name], PRINTED[name]
    np.testing.assert_allclose(s.object_pose0, printed["pose0"], atol=PAPER_TOL)
    np.testing.assert_allclose(s.object_pose_des, printed["pose_des"], atol=PAPER_TOL)
    assert not any(s.object_velocity0 or [])  # v_O(0) = 0
    for a, q0, q_des in zip(s.agents, printed["q0"], printed["q_des"], strict=True):
        np.testing.assert_allclose(a.q0, q0, atol=PAPER_TOL)
        np.testing.assert_allclose(a.q_des, q_des, atol=PAPER_TOL)
    # the built-in states satisfy the grasps to round-off
    for x in (s.x0, s.x_des):
        assert np.abs(np.array(s.system.grasp_residual(x))).max() < 1e-9


@pytest.mark.parametrize("name", ["paper-1", "paper-2"])
@pytest.mark.parametrize("which", ["0", "_des"])
def test_forward_kinematics_of_printed_joints_give_the_printed_object_pose(scenarios, name, which):
    """Each agent's printed q_i, through FK and its grasp, puts the object at the printed pose."""
    s, printed = scenarios[name], PRINTED[name]
    sy = s.system
    pose = np.array(printed[f"pose{which}"], float)
    for i, q in enumerate(printed[f"q{which}"]):
        out = sy.agent_terms[i](q, np.zeros(4))
        p_E, R_E = np.array(out[10]).ravel(), np.array(out[11])
        grasp = sy.grasps[i]
        R_O = R_E @ grasp.rotation.T  # R_E = R_O R^O_E
        p_O = p_E - R_O @ np.array(grasp.xyz)  # p_E = p_O + R_O p^O_E
        np.testing.assert_allclose(p_O, pose[:3], atol=PAPER_TOL, err_msg=f"{name} agent {i}")
        np.testing.assert_allclose(R_O, rx(pose[3]), atol=PAPER_TOL, err_msg=f"{name} agent {i}")


def test_end_effector_table_of_the_notes(scenarios):
    sy = scenarios["paper-1"].system
    for q, p_E, phi_E in EE_TABLE:
        i = 0 if q[2] > 0 else 1
        out = sy.agent_terms[i](q, np.zeros(4))
        np.testing.assert_allclose(np.array(out[10]).ravel(), p_E, atol=PAPER_TOL)
        np.testing.assert_allclose(np.array(out[11]), rx(phi_E), atol=PAPER_TOL)
    q = np.concatenate([EE_TABLE[0][0], EE_TABLE[1][0]])
    pose = np.array(sy.ee_pose(q))
    np.testing.assert_allclose(pose[:, :3], [EE_TABLE[0][1], EE_TABLE[1][1]], atol=PAPER_TOL)
    np.testing.assert_allclose(pose[:, 3:], [[PI / 2, 0, 0], [-PI / 2, 0, 0]], atol=PAPER_TOL)


def test_agents_have_the_notes_arm_geometry(scenario, rng):
    """p_E = [x_B, y_B - (l1 s1 + l2 s12), h + l1 c1 + l2 c12], R_E = Rx(a1 + a2) for random joints."""
    sy = scenario.system
    for i in range(sy.n_agents):
        for _ in range(5):
            x, y, a1, a2 = rng.uniform(-3, 3, 4)
            out = sy.agent_terms[i]([x, y, a1, a2], np.zeros(4))
            expected = [
                x,
                y - (L1 * np.sin(a1) + L2 * np.sin(a1 + a2)),
                SHOULDER + L1 * np.cos(a1) + L2 * np.cos(a1 + a2),
            ]
            np.testing.assert_allclose(np.array(out[10]).ravel(), expected, atol=1e-12)
            np.testing.assert_allclose(np.array(out[11]), rx(a1 + a2), atol=1e-12)


def test_jacobian_determinant_is_minus_l1_sin_a1(scenario, rng):
    """det J_i = -l1 sin(a_i1): singular exactly where the paper says, sin(a_i1) = 0."""
    sy = scenario.system
    qs = []
    for i in range(sy.n_agents):
        for _ in range(10):
            q = rng.uniform(-3, 3, 4)
            J = np.array(sy.agent_terms[i](q, np.zeros(4))[0])
            assert J.shape == (4, 4)
            assert np.linalg.det(J) == pytest.approx(-L1 * np.sin(q[2]), abs=1e-12)
        qs.append(q)
    # manipulability det(J J^T) = (l1 sin a1)^2 for every agent
    det = np.array(sy.manipulability(np.concatenate(qs))).ravel()
    np.testing.assert_allclose(det, [(L1 * np.sin(q[2])) ** 2 for q in qs], atol=1e-12)


# ----------------------------------------------------------------------------- 2. inertia and skew symmetry


def test_agent_inertias_and_skew_symmetry(scenario, derived, rng):
    """Per agent: B_i, M_i SPD; B_i_dot - 2 N_i and M_i_dot - 2 C_i skew; J_dot = dJ/dt."""
    d = derived(scenario)
    for i, fn in enumerate(d.agents):
        for _ in range(8):
            q = random_joints(rng, agent_sign(scenario, i))
            _, J_dot, B, K_B, M, K_M, J_dot_ref = (np.array(v) for v in fn(q, rng.normal(size=4)))
            assert_spd(B, f"B_{i}")
            assert_spd(M, f"M_{i}")
            assert_skew(K_B, 1e-12, f"B_{i}_dot - 2 N_{i}")
            assert_skew(K_M, 1e-9, f"M_{i}_dot - 2 C_{i}")
            np.testing.assert_allclose(J_dot, J_dot_ref, atol=1e-12)


def test_coupled_inertia_spd_and_M_dot_minus_2C_skew(scenario, derived, rng):
    """M~ SPD and M~_dot - 2 C~ skew, with M~_dot = (dM~/dx) f(x, u) at consistent states."""
    d = derived(scenario)
    for x in states(scenario, rng):
        u = rng.uniform(-10, 10, scenario.system.nu)
        M, K = (np.array(v) for v in d.coupled_skew(x, u))
        assert_spd(M, "M~")
        assert_skew(K, 1e-9, "M~_dot - 2 C~")


# ----------------------------------------------------------------------------- 3. energy


def test_energy_rate_equals_input_power(scenario, derived, rng):
    """d/dt energy(x) along f(x, u) = (G v_O)^T u: gravity and Coriolis terms do no work."""
    d = derived(scenario)
    for x in states(scenario, rng):
        u = rng.uniform(-10, 10, scenario.system.nu)
        dE, power = (float(v) for v in d.power(x, u))
        assert dE == pytest.approx(power, abs=1e-8)


# ----------------------------------------------------------------------------- kinematic consistency


def test_state_derivative_keeps_the_grasp(scenario, derived, rng):
    """At consistent states d/dt grasp_residual along f is zero, and J_i qdot_i = J_{O_i} v_O."""
    d = derived(scenario)
    sy = scenario.system
    m = sy.m
    for x in states(scenario, rng):
        u = rng.uniform(-10, 10, sy.nu)
        np.testing.assert_allclose(np.array(d.residual_rate(x, u)).ravel(), 0, atol=1e-10)
        xdot = np.array(sy.f(x, u)).ravel()
        # phi only: the representation Jacobian is the identity, x_O_dot = v_O
        np.testing.assert_allclose(xdot[:m], x[m : 2 * m], atol=1e-14)
        np.testing.assert_allclose(np.array(sy.qdot(x)).ravel(), xdot[2 * m :], atol=1e-14)
        for i, sl in enumerate(sy.q_slices):
            out = sy.agent_terms[i](x[2 * m :][sl], xdot[2 * m :][sl])
            J, J_O = np.array(out[0]), np.array(out[8])
            np.testing.assert_allclose(J @ xdot[2 * m :][sl], J_O @ x[m : 2 * m], atol=1e-12)


def test_inverse_kinematics_satisfies_the_grasps(scenario, rng):
    sy = scenario.system
    for x in states(scenario, rng, 3):
        np.testing.assert_allclose(np.array(sy.grasp_residual(x)).ravel(), 0, atol=1e-10)


def test_collision_bodies_follow_the_state(scenario, rng):
    """Each body's shape_inv is the inverse of its shape; the object's ellipsoid is centred on it."""
    sy = scenario.system
    for x in states(scenario, rng, 2):
        centers, shapes, shapes_inv = (np.array(t) for t in sy.bodies(x))
        assert centers.shape == (sy.n_bodies, 3) == (len(sy.body_names()), 3)
        for k in range(sy.n_bodies):
            P, Q = shapes[3 * k : 3 * k + 3], shapes_inv[3 * k : 3 * k + 3]
            np.testing.assert_allclose(P @ Q, np.eye(3), atol=1e-10)
        p_O, eta = (np.array(t).ravel() for t in sy.full_pose(ca.DM(x[: sy.m])))
        R_O = Rotation.from_euler("XYZ", eta).as_matrix()
        np.testing.assert_allclose(centers[-1], p_O + R_O @ np.array(sy.object.body.center), atol=1e-12)


# ----------------------------------------------------------------------------- 5. f


def test_f_jacobians_against_finite_differences(scenario, derived, rng):
    d = derived(scenario)
    sy = scenario.system
    h = 1e-5
    for x in states(scenario, rng, 3):
        u = rng.uniform(-10, 10, sy.nu)
        Jx, Ju = (np.array(v) for v in d.jacobians(x, u))

        def f(xx, uu):
            return np.array(sy.f(xx, uu)).ravel()

        Jx_fd = np.column_stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(sy.nx)])
        Ju_fd = np.column_stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(sy.nu)])
        np.testing.assert_allclose(Jx, Jx_fd, atol=1e-6 * max(1.0, np.abs(Jx).max()))
        np.testing.assert_allclose(Ju, Ju_fd, atol=1e-8 * max(1.0, np.abs(Ju).max()))


def test_f_jacobian_of_the_implicit_form_against_finite_differences(scenario, rng):
    sy = scenario.system
    for x in states(scenario, rng, 3):
        theta = np.array(sy.theta_nominal) * rng.uniform(0.7, 1.3, len(sy.theta_nominal))
        assert_f_jacobian_matches_finite_differences(sy, x, rng.uniform(-10, 10, sy.nu), theta)


def test_f_agrees_with_joint_space_agents_and_newton_euler_object(scenario, rng):
    """An independent derivation of v_O_dot (no task-space M_i, C_i):

    differentiate the rigid grasp J_i qdot_i = J_{O_i} v_O for qddot_i, get the force on
    the object from the joint-space model B qdd + N qd + g_q = J^T u_i - J^T lambda_i, and
    check the object's Newton-Euler equation M_O v_dot + C_O v + g_O = sum J_{O_i}^T lambda_i.
    """
    sy = scenario.system
    m, S = sy.m, sy.S
    for x in states(scenario, rng):
        u = rng.uniform(-10, 10, sy.nu)
        xdot = np.array(sy.f(x, u)).ravel()
        v, v_dot = x[m : 2 * m], xdot[m : 2 * m]
        q, qdot = x[2 * m :], xdot[2 * m :]
        wrench = np.zeros(m)
        for i, sl in enumerate(sy.q_slices):
            J, J_dot, B, N, g_q, _, _, _, J_O, J_O_dot, *_ = (
                np.array(t) for t in sy.agent_terms[i](q[sl], qdot[sl])
            )
            g_q = g_q.ravel()
            qdd = np.linalg.solve(J, J_O @ v_dot + J_O_dot @ v - J_dot @ qdot[sl])
            lam = u[i * m : (i + 1) * m] - np.linalg.solve(J.T, B @ qdd + N @ qdot[sl] + g_q)
            wrench += J_O.T @ lam
        _, eta = (np.array(t).ravel() for t in sy.full_pose(ca.DM(x[:m])))
        M_O, C_O, g_O = (np.array(t) for t in object_dynamics(sy.object, ca.DM(eta), ca.DM(S.T @ v)[3:]))
        newton_euler = S @ M_O @ S.T @ v_dot + S @ C_O @ S.T @ v + S @ g_O.ravel()
        np.testing.assert_allclose(newton_euler, wrench, atol=1e-9)


def test_f_solves_the_papers_coupled_dynamics(scenario, rng):
    """f's v_O_dot satisfies M~ v_O_dot + C~ v_O + g~ = G^T u (eq. coupled dynamics 2) with coupled(x)."""
    sy = scenario.system
    m = sy.m
    for x in states(scenario, rng):
        u = rng.uniform(-10, 10, sy.nu)
        v_dot = np.array(sy.f(x, u)).ravel()[m : 2 * m]
        M, C, g, G, _ = (np.array(t) for t in sy.coupled(x))
        np.testing.assert_allclose(M @ v_dot + C @ x[m : 2 * m] + g.ravel(), G.T @ u, atol=1e-9)


def test_holding_wrench_is_an_equilibrium_input(scenario):
    """u_des = holding_wrench(x) balances gravity: G^T u = g~ and f(x_rest, u_des) = 0."""
    sy = scenario.system
    for x in (scenario.x0, scenario.x_des):
        u = sy.holding_wrench(x)
        _, _, g_t, G, _ = (np.array(v) for v in sy.coupled(x))
        np.testing.assert_allclose(G.T @ u, g_t.ravel(), atol=1e-10)
        np.testing.assert_allclose(np.array(sy.f(x, u)).ravel(), 0, atol=1e-10)
        # and it is the minimum-norm such wrench: no component in the internal-force space (null G^T)
        null = np.linalg.svd(G.T)[2][G.shape[1] :]
        np.testing.assert_allclose(null @ u, 0, atol=1e-10)


# ----------------------------------------------------------------------------- 4. free motion


def test_free_motion_keeps_the_grasp_rigid(scenario):
    """10 s of f under a constant holding wrench from a small initial velocity: the object
    and the arms, integrated separately (x_O from f_1, q from f_3), stay rigidly attached."""
    sy = scenario.system
    m = sy.m
    x0 = scenario.x0.copy()
    u = sy.holding_wrench(x0)
    x0[m : 2 * m] = [0.02, 0.01, 0.01, 0.02]  # moves the bases and, through z and phi, the arms

    sol = solve_ivp(
        lambda t, x: np.array(sy.f(x, u)).ravel(),
        (0.0, 10.0),
        x0,
        method="DOP853",
        rtol=1e-11,
        atol=1e-12,
        t_eval=np.linspace(0.0, 10.0, 201),
    )
    assert sol.success, sol.message
    det_min = min(scenario.problem.situation.limits.det_min)

    def relative_poses(x):
        p_O, eta = (np.array(t).ravel() for t in sy.full_pose(ca.DM(x[:m])))
        R_O = Rotation.from_euler("XYZ", eta).as_matrix()
        out = []
        for i, sl in enumerate(sy.q_slices):
            terms = sy.agent_terms[i](x[2 * m :][sl], np.zeros(sl.stop - sl.start))
            p_E, R_E = np.array(terms[10]).ravel(), np.array(terms[11])
            out.append((R_O.T @ (p_E - p_O), R_O.T @ R_E))  # end-effector pose in the object frame
        return out

    start = relative_poses(x0)
    moved = 0.0
    for x in sol.y.T:
        assert np.array(sy.manipulability(x[2 * m :])).min() > det_min, "trajectory reached a singularity"
        assert np.abs(np.array(sy.grasp_residual(x))).max() < 1e-6
        for (p, R), (p0, R0) in zip(relative_poses(x), start, strict=True):
            np.testing.assert_allclose(p, p0, atol=1e-6)
            np.testing.assert_allclose(R, R0, atol=1e-6)
        moved = max(moved, float(np.abs(x[2 * m :] - x0[2 * m :]).max()))
    assert moved > 0.1  # the joints really moved: the test is not trivially at rest


def test_an_offset_load_keeps_the_energy_balance(scenario, rng):
    """f_param with another mass, the centre of mass off the object frame and an external wrench
    w on the object: dE/dt = (G v_O)^T u + v_O^T w."""
    sy = scenario.system
    x, u, theta = sy.x_sym, sy.u_sym, sy.theta_sym
    m = sy.m
    _, _, _, G, _ = sy.coupled_param(x, theta)
    v6 = ca.DM(sy.S.T) @ x[m : 2 * m]
    fn = ca.Function(
        "balance",
        [x, u, theta],
        [
            ca.jtimes(sy.energy_param(x, theta), x, sy.f_param(x, u, theta)),
            (G @ x[m : 2 * m]).T @ u + ca.dot(v6, theta[10:16]),  # inputs' and the external wrench's power
        ],
    )
    load = sy.theta_nominal.copy()
    load[0] *= 1.3
    load[1:4] = [0.0, 0.05, -0.03]
    load[10:16] = [0.5, -0.3, 1.2, 0.1, 0.2, -0.1]  # a push on the object
    for x0 in states(scenario, rng, 3):
        us = rng.uniform(-10, 10, sy.nu)
        dE, power = (float(np.array(v).item()) for v in fn(x0, us, load))
        assert dE == pytest.approx(power, rel=1e-8, abs=1e-8)
    np.testing.assert_allclose(
        np.array(sy.f_param(x0, us, sy.theta_nominal)), np.array(sy.f(x0, us)), rtol=1e-12, atol=1e-12
    )


def test_agents_of_one_kind_share_their_derivatives_and_others_do_not(rng):
    """paper-2 with agent2's base 40 % heavier: agents 1 and 3 (one robot, two grasps) share
    one closed-chain function, agent2 has its own, and f's Jacobian calls them once per agent.
    f's Jacobian matches central differences of f, and f keeps the energy balance, whose
    inertias are each agent's own (a shared function that lost the heavier base fails it)."""
    from coopmpc.scenario import builtin_text, parse_scenario, parse_yaml, set_field

    data = parse_yaml(builtin_text("paper-2"), "paper-2")
    set_field(data, "agents.1.base", dict(data["agents"][1]["base"], mass=7.0))
    mixed = Case(parse_scenario(data))
    system = mixed.system
    kinds = [id(terms) for terms in system._chain_terms]
    assert kinds[0] == kinds[2] and kinds[1] != kinds[0]
    jac = system.f_param.jacobian()
    nodes = (jac.instruction_MX(k) for k in range(jac.n_instructions()))
    called = [n.which_function() for n in nodes if n.is_call()]
    called = [fn for fn in called if fn.name() == "closed_chain_jacobian"]
    assert len(called) == 3 and len({fn.serialize() for fn in called}) == 2
    power = Derived(system).power
    for x in states(mixed, rng, 3):
        u = rng.uniform(-10, 10, system.nu)
        assert_f_jacobian_matches_finite_differences(system, x, u, np.array(system.theta_nominal))
        dE, work = (float(v) for v in power(x, u))
        assert dE == pytest.approx(work, abs=1e-8)
