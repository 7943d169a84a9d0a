"""Kinematics and dynamics of serial chains (coopmpc.robots).

Properties: the geometric Jacobian is the derivative of forward kinematics, the base
block of an agent's Jacobian is the paper's J_B(eta_B), B is symmetric positive
definite, B_dot - 2 N is skew-symmetric, N q_dot and g_q are the Lagrangian's terms,
the task-space model keeps these properties; and an independent implementation
(Pinocchio, on the UR5 and Panda URDFs of example-robot-data) agrees with ours.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from helpers import assert_skew, assert_spd, missing, time_derivative
from scipy.spatial.transform import Rotation

from coopmpc.geometry import euler_rate_jacobian, euler_to_rotation, skew
from coopmpc.robots import (
    Chain,
    Joint,
    Link,
    base_joints,
    forward_kinematics,
    geometric_jacobian,
    inverse_dynamics,
    joint_space_dynamics,
    potential_energy,
    resolve_urdf,
    resolved_rates,
    robot_model_dirs,
    rod_link,
    task_space_dynamics,
    urdf_joints,
)

# ----------------------------------------------------------------------------- test chains


def random_inertia(rng: np.random.Generator, mass: float) -> tuple:
    """A physically valid inertia (principal moments satisfying the triangle inequality), rotated."""
    a, b, c = rng.uniform(0.05, 0.5, 3)  # half-extents of a box
    moments = mass / 3 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    R = Rotation.random(random_state=np.random.RandomState(int(rng.integers(1 << 30)))).as_matrix()
    return tuple(map(tuple, R @ np.diag(moments) @ R.T))


def paper_arm() -> Chain:
    """The paper's agent (shared notes): planar cart x, y and two revolute joints about x."""
    joints = base_joints(["x", "y"], Link("base", 5.0, inertia=((0.2, 0, 0), (0, 0.2, 0), (0, 0, 0.2))))
    joints.append(Joint("a1", "revolute", rod_link("l1", 0.1, 1.0), (1.0, 0, 0), (0, 0, 0.2)))
    joints.append(Joint("a2", "revolute", rod_link("l2", 0.1, 1.0), (1.0, 0, 0), (0, 0, 1.0)))
    return Chain(tuple(joints), tool_xyz=(0, 0, 1.0))


def random_chain(rng: np.random.Generator) -> Chain:
    """A full 6-DOF base (x, y, z, phi, theta, psi) and an arm with revolute, prismatic and fixed joints."""
    base = Link("base", 3.0, tuple(rng.normal(size=3) * 0.1), random_inertia(rng, 3.0))
    joints = base_joints(["x", "y", "z", "phi", "theta", "psi"], base)
    for k, kind in enumerate(["revolute", "prismatic", "fixed", "revolute"]):
        axis = rng.normal(size=3)
        mass = float(rng.uniform(0.2, 2.0))
        link = Link(f"link{k}", mass, tuple(rng.normal(size=3) * 0.2), random_inertia(rng, mass))
        joints.append(
            Joint(
                f"j{k}",
                kind,
                link,
                tuple(axis / np.linalg.norm(axis)),
                tuple(rng.normal(size=3) * 0.3),
                tuple(rng.uniform(-np.pi, np.pi, 3)),
            )
        )
    return Chain(
        tuple(joints), tool_xyz=tuple(rng.normal(size=3) * 0.2), tool_rpy=tuple(rng.uniform(-1, 1, 3))
    )


class Model:
    """Numeric CasADi functions of a chain, built once."""

    def __init__(self, chain: Chain) -> None:
        self.chain = chain
        n = self.n = chain.nq
        q, dq = ca.SX.sym("q", n), ca.SX.sym("dq", n)
        frames = forward_kinematics(chain, q)
        ee = frames["ee"]
        J = geometric_jacobian(ee, ee.p, n)
        B, N, g = joint_space_dynamics(chain, q, dq)
        U = potential_energy(chain, q)
        T = 0.5 * dq.T @ B @ dq
        self.fk = ca.Function("fk", [q], [ee.p, ee.R])
        self.jac = ca.Function("ee_jacobian", [q], [J])
        # every link frame, with the Jacobian of its centre of mass
        self.links = {}
        for k, joint in enumerate(chain.joints):
            fr = frames[joint.child.name]
            c = fr.p + fr.R @ ca.DM(joint.child.com)
            self.links[joint.child.name] = ca.Function(
                f"link{k}", [q], [c, fr.R, geometric_jacobian(fr, c, n)]
            )
        ddq = ca.SX.sym("ddq", n)
        self.rnea = ca.Function("rnea", [q, dq, ddq], [inverse_dynamics(chain, q, dq, ddq)])
        self.dyn = ca.Function(
            "dyn",
            [q, dq],
            [
                B,
                N,
                g,
                time_derivative(B, q, dq),
                N @ dq,
                # Lagrange: d/dt(dT/dqdot) - dT/dq = B qdd + (B_dot qdot - dT/dq)
                ca.jtimes(B @ dq, q, dq) - ca.gradient(T, q),
                ca.gradient(U, q),
            ],
        )

    def random_q(self, rng: np.random.Generator) -> np.ndarray:
        lo = [j.lower if j.lower is not None else -np.pi for j in self.chain.moving]
        hi = [j.upper if j.upper is not None else np.pi for j in self.chain.moving]
        return rng.uniform(lo, hi)


@pytest.fixture(scope="module")
def paper_model() -> Model:
    return Model(paper_arm())


@pytest.fixture(scope="module")
def random_model() -> Model:
    return Model(random_chain(np.random.default_rng(7)))


@pytest.fixture(scope="module", params=["paper", "random"])
def model(request, paper_model, random_model) -> Model:
    return paper_model if request.param == "paper" else random_model


# ----------------------------------------------------------------------------- kinematics


def test_forward_kinematics_of_paper_arm_is_the_notes_formula(paper_model, rng):
    """p_E = [x_B, y_B - (l1 s1 + l2 s12), h + l1 c1 + l2 c12], R_E = Rx(a1 + a2)."""
    for _ in range(10):
        x, y, a1, a2 = rng.uniform(-3, 3, 4)
        p, R = (np.array(v) for v in paper_model.fk([x, y, a1, a2]))
        expected = [x, y - (np.sin(a1) + np.sin(a1 + a2)), 0.2 + np.cos(a1) + np.cos(a1 + a2)]
        np.testing.assert_allclose(p.ravel(), expected, atol=1e-14)
        np.testing.assert_allclose(R, Rotation.from_rotvec([a1 + a2, 0, 0]).as_matrix(), atol=1e-14)


def test_paper_arm_jacobian_determinant_is_minus_l1_sin_a1(paper_model, rng):
    """The 4x4 agent Jacobian (rows x, y, z, omega_x) is singular exactly where sin(a1) = 0."""
    for _ in range(10):
        q = rng.uniform(-3, 3, 4)
        J = np.array(paper_model.jac(q))[[0, 1, 2, 3], :]
        assert np.linalg.det(J) == pytest.approx(-np.sin(q[2]), abs=1e-13)


def test_frames_are_rotations(model, rng):
    for _ in range(5):
        q = model.random_q(rng)
        _, R = model.fk(q)
        R = np.array(R)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-13)


def fd_velocity(fk, q: np.ndarray, qdot: np.ndarray, h: float = 1e-6):
    """Linear and angular velocity of a frame along qdot by central differences (S(w) = R_dot R^T)."""
    p_p, R_p = (np.array(v) for v in fk(q + h * qdot))
    p_m, R_m = (np.array(v) for v in fk(q - h * qdot))
    _, R = (np.array(v) for v in fk(q))
    W = (R_p - R_m) / (2 * h) @ R.T
    return ((p_p - p_m) / (2 * h)).ravel(), np.array([W[2, 1], W[0, 2], W[1, 0]]), W


def test_geometric_jacobian_against_finite_differences(model, rng):
    """[v; omega] = J qdot for the end-effector and for each link's centre of mass."""
    for _ in range(5):
        q, qdot = model.random_q(rng), rng.normal(size=model.n)
        v, w, W = fd_velocity(model.fk, q, qdot)
        np.testing.assert_allclose(W, -W.T, atol=1e-8)
        Jq = np.array(model.jac(q)) @ qdot
        np.testing.assert_allclose(Jq[:3], v, atol=1e-8)
        np.testing.assert_allclose(Jq[3:], w, atol=1e-8)
        for name, fn in model.links.items():

            def com_frame(qq, fn=fn):
                c, R, _ = fn(qq)
                return c, R

            v, w, _ = fd_velocity(com_frame, q, qdot)
            Jq = np.array(fn(q)[2]) @ qdot
            np.testing.assert_allclose(Jq[:3], v, atol=1e-8, err_msg=name)
            np.testing.assert_allclose(Jq[3:], w, atol=1e-8, err_msg=name)


def test_base_block_of_agent_jacobian_is_the_papers(random_model, rng):
    """J_i = [[I, -S(R_B k_p) J_B, .], [0, J_B(eta_B), .]] (paper, eq. diff_kinematics_2)."""
    for _ in range(5):
        q = random_model.random_q(rng)
        q[4] = rng.uniform(-1.4, 1.4)  # theta of the base away from the representation singularity
        J = np.array(random_model.jac(q))
        p_E, _ = random_model.fk(q)
        eta = q[3:6]
        J_B = np.array(ca.DM(euler_rate_jacobian(eta)))
        R_B_kp = np.array(p_E).ravel() - q[:3]  # p_E = p_B + R_B k_p
        np.testing.assert_allclose(J[:3, :3], np.eye(3), atol=1e-14)
        np.testing.assert_allclose(J[3:, :3], 0, atol=1e-14)
        np.testing.assert_allclose(J[3:, 3:6], J_B, atol=1e-13)
        np.testing.assert_allclose(J[:3, 3:6], -np.array(ca.DM(skew(R_B_kp))) @ J_B, atol=1e-13)
        # the base body frame is R_B(eta_B) = Rx Ry Rz, as in the paper
        _, R_B, _ = random_model.links["base"](q)
        np.testing.assert_allclose(np.array(R_B), np.array(ca.DM(euler_to_rotation(eta))), atol=1e-14)


# ----------------------------------------------------------------------------- joint-space dynamics


def test_inertia_is_symmetric_positive_definite(model, rng):
    for _ in range(10):
        B = np.array(model.dyn(model.random_q(rng), np.zeros(model.n))[0])
        assert_spd(B, "B")


def test_B_dot_minus_2N_is_skew_symmetric(model, rng):
    for _ in range(10):
        B, N, _, B_dot, *_ = (np.array(v) for v in model.dyn(model.random_q(rng), rng.normal(size=model.n)))
        assert_skew(B_dot - 2 * N, 1e-12, "B_dot - 2N")


def test_coriolis_and_gravity_are_the_lagrangian_terms(model, rng):
    """N qdot = B_dot qdot - dT/dq (T = qdot^T B qdot / 2) and g_q = dU/dq (U: potential_energy)."""
    for _ in range(10):
        _, _, g, _, Nqd, lagrange, dU = (
            np.array(v) for v in model.dyn(model.random_q(rng), rng.normal(size=model.n))
        )
        np.testing.assert_allclose(Nqd, lagrange, atol=1e-12)
        np.testing.assert_allclose(g, dU, atol=1e-12)


def test_newton_euler_inverse_dynamics_is_the_lagrangian_model(model, rng):
    """inverse_dynamics(q, qdot, qddot) = B qddot + N qdot + g_q (revolute, prismatic, fixed joints)."""
    for _ in range(5):
        q, qd, qdd = model.random_q(rng), rng.normal(size=model.n), rng.normal(size=model.n)
        B, N, g, *_ = (np.array(v) for v in model.dyn(q, qd))
        tau = np.array(model.rnea(q, qd, qdd)).ravel()
        scale = max(1.0, np.abs(tau).max())
        np.testing.assert_allclose(tau, B @ qdd + N @ qd + g.ravel(), atol=1e-10 * scale)


def test_translational_inertia_of_the_base_is_the_total_mass(paper_model, random_model, rng):
    """Pushing the base by a world translation moves every body: B_pp = (sum of masses) I."""
    for m, n_trans in ((paper_model, 2), (random_model, 3)):
        total = sum(j.child.mass for j in m.chain.joints)
        B = np.array(m.dyn(m.random_q(rng), np.zeros(m.n))[0])
        np.testing.assert_allclose(B[:n_trans, :n_trans], total * np.eye(n_trans), atol=1e-12)
        # and the generalized gravity force on the base translations is the total weight
        g = np.array(m.dyn(m.random_q(rng), np.zeros(m.n))[2]).ravel()
        weight = -total * np.array(m.chain.gravity)
        np.testing.assert_allclose(g[:n_trans], weight[:n_trans], atol=1e-12)


def test_rod_link_is_a_thin_uniform_rod():
    link = rod_link("r", 2.0, 3.0, axis=1)
    assert link.com == (0.0, 1.5, 0.0)
    I = np.array(link.inertia)
    assert I[0, 0] == pytest.approx(2.0 * 9.0 / 12) and I[2, 2] == pytest.approx(2.0 * 9.0 / 12)
    assert 0 < I[1, 1] < 1e-3 * I[0, 0]


# ----------------------------------------------------------------------------- task-space dynamics


def task_space_function(chain: Chain, rows: slice, weight: str | np.ndarray | None = None) -> ca.Function:
    """M, C, g of an agent with task rows of the 6-D Jacobian, their derivatives, and J^W."""
    n = chain.nq
    q, dq = ca.SX.sym("q", n), ca.SX.sym("dq", n)
    ee = forward_kinematics(chain, q)["ee"]
    J = geometric_jacobian(ee, ee.p, n)[rows, :]
    B, N, g_q = joint_space_dynamics(chain, q, dq)
    W = B if isinstance(weight, str) else weight
    M, C, g = task_space_dynamics(J, B, N, g_q, q, dq, W)
    J_w = resolved_rates(J, ca.DM.eye(J.shape[0]), W)
    return ca.Function("ts", [q, dq], [M, C, g, time_derivative(M, q, dq), J, B, g_q, J_w])


@pytest.fixture(scope="module")
def task_space(paper_model):
    """The paper's 4x4 agent."""
    return task_space_function(paper_model.chain, slice(0, 4))


def test_task_space_inertia_and_skew_symmetry(task_space, rng):
    """M = J^-T B J^-1 SPD, M_dot - 2C skew, g = J^-T g_q (same power as the joint-space gravity)."""
    for _ in range(10):
        q = np.r_[rng.uniform(-3, 3, 2), rng.uniform(0.2, 1.4) * rng.choice([-1, 1]), rng.uniform(-1.5, 1.5)]
        M, C, g, M_dot, J, B, g_q, _ = (np.array(v) for v in task_space(q, rng.normal(size=4)))
        assert_spd(M, "M_i")
        Jinv = np.linalg.inv(J)
        np.testing.assert_allclose(M, Jinv.T @ B @ Jinv, rtol=1e-10, atol=1e-12)
        assert_skew(M_dot - 2 * C, 1e-10, "M_i_dot - 2 C_i")
        np.testing.assert_allclose(g, Jinv.T @ g_q, atol=1e-10)


def test_redundant_agent_with_the_inertia_weight_is_the_papers_task_space_model(random_model, rng):
    """9 joints, 6 task coordinates, W = B: J^W = Jbar, M = (J B^-1 J^T)^-1, g = M J B^-1 g_q."""
    fn = task_space_function(random_model.chain, slice(0, 6), "inertia")
    for _ in range(5):
        q = random_model.random_q(rng)
        M, C, g, M_dot, J, B, g_q, J_w = (np.array(v) for v in fn(q, rng.normal(size=9)))
        assert J.shape == (6, 9)
        np.testing.assert_allclose(J @ J_w, np.eye(6), atol=1e-9)
        M_paper = np.linalg.inv(J @ np.linalg.solve(B, J.T))
        np.testing.assert_allclose(M, M_paper, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(J_w, np.linalg.solve(B, J.T) @ M_paper, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(g, M_paper @ J @ np.linalg.solve(B, g_q), rtol=1e-8, atol=1e-9)
        assert_spd(M, "M_i")
        assert_skew(M_dot - 2 * C, 1e-8 * np.abs(M_dot).max(), "M_i_dot - 2 C_i")


def test_weighted_resolution_is_the_least_weighted_norm_right_inverse(random_model, rng):
    """With W = diag(w): q_dot = J^W v solves min q_dot^T W q_dot s.t. J q_dot = v (its KKT system)."""
    w = rng.uniform(0.1, 10, 9)
    fn = task_space_function(random_model.chain, slice(0, 6), np.diag(w))
    for _ in range(5):
        q = random_model.random_q(rng)
        M, C, g, M_dot, J, B, g_q, J_w = (np.array(v) for v in fn(q, rng.normal(size=9)))
        v = rng.normal(size=6)
        kkt = np.block([[np.diag(w), J.T], [J, np.zeros((6, 6))]])
        qdot = np.linalg.solve(kkt, np.r_[np.zeros(9), v])[:9]
        np.testing.assert_allclose(J_w @ v, qdot, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(M, J_w.T @ B @ J_w, rtol=1e-10, atol=1e-10)
        assert_skew(M_dot - 2 * C, 1e-8 * np.abs(M_dot).max(), "M_i_dot - 2 C_i")


def test_resolved_rates_need_at_least_as_many_joints_as_task_coordinates():
    J = ca.SX.sym("J", 4, 3)
    with pytest.raises(ValueError, match="fewer joints than task coordinates"):
        resolved_rates(J, ca.DM.eye(4))


# ----------------------------------------------------------------------------- builders


def test_base_joints_reject_out_of_order_dofs():
    with pytest.raises(ValueError, match="order"):
        base_joints(["y", "x"], Link("base", 1.0))
    with pytest.raises(ValueError):
        base_joints(["x", "x"], Link("base", 1.0))


# ----------------------------------------------------------------------------- Pinocchio cross-check


def find_urdf(relative: str) -> Path | None:
    """The example-robot-data URDF at ``robots/<relative>``, or None."""
    try:
        return resolve_urdf(f"package://{relative}", Path.cwd())
    except FileNotFoundError:
        return None


def chain_only_urdf(path: Path, root: str, tip: str) -> str:
    """The URDF reduced to the links and joints between root and tip.

    Pinocchio's full model of the Panda also holds the hand and fingers below
    ``panda_link8``; their masses load joints 1-7, while our chain ends at the tip.
    The dynamics are compared on this reduced model, which describes exactly the chain.
    """
    robot = ET.parse(path).getroot()
    by_child = {el.find("child").get("link"): el for el in robot.findall("joint")}
    links, joints, link = {tip}, set(), tip
    while link != root:
        el = by_child[link]
        joints.add(el.get("name"))
        link = el.find("parent").get("link")
        links.add(link)
    for el in list(robot):
        if not (
            (el.tag == "link" and el.get("name") in links) or (el.tag == "joint" and el.get("name") in joints)
        ):
            robot.remove(el)
    return ET.tostring(robot, encoding="unicode")


ROBOTS = [
    pytest.param("ur_description/urdf/ur5_robot.urdf", "base_link", "ee_link", 6, id="ur5"),
    pytest.param("panda_description/urdf/panda.urdf", "panda_link0", "panda_link8", 7, id="panda"),
    pytest.param(
        "tiago_description/robots/tiago_no_hand.urdf", "base_footprint", "arm_tool_link", 8, id="tiago"
    ),
    pytest.param(
        "hextilt_description/urdf/hextilt_flying_arm_5.urdf",
        "hextilt__base_link",
        "flying_arm_5__gripper",
        5,
        id="hextilt_flying_arm_5",
    ),
]


@pytest.mark.parametrize("relative, root, tip, n_joints", ROBOTS)
def test_against_pinocchio(relative, root, tip, n_joints):
    """FK of the tip, 6xn Jacobian (LOCAL_WORLD_ALIGNED), crba, gravity and Coriolis, to 1e-9."""
    try:
        import pinocchio as pin
    except ImportError:
        missing("Pinocchio (pip package 'pin') is not installed")
    path = find_urdf(relative)
    if path is None:
        missing(f"example-robot-data's {relative} not found in {[str(d) for d in robot_model_dirs()]}")
    chain = Chain(tuple(urdf_joints(path, root, tip)))
    assert chain.nq == n_joints
    ours = Model(chain)

    full = pin.buildModelFromUrdf(str(path))  # may hold extra joints (the Panda's fingers)
    reduced = pin.buildModelFromXML(chain_only_urdf(path, root, tip))
    assert reduced.nq == n_joints
    for pm in (full, reduced):
        assert np.allclose(pm.gravity.linear, chain.gravity)
    idx_full = [full.joints[full.getJointId(name)].idx_q for name in chain.joint_names]
    idx_v_full = [full.joints[full.getJointId(name)].idx_v for name in chain.joint_names]
    idx_red = [reduced.joints[reduced.getJointId(name)].idx_v for name in chain.joint_names]
    assert 0 not in [full.getJointId(n) for n in chain.joint_names]  # every joint found by name
    # joint limits read the same by both parsers
    for k, j in enumerate(chain.moving):
        assert j.lower == pytest.approx(full.lowerPositionLimit[idx_full[k]])
        assert j.upper == pytest.approx(full.upperPositionLimit[idx_full[k]])

    d_full, d_red = full.createData(), reduced.createData()
    tip_f, root_f = full.getFrameId(tip), full.getFrameId(root)
    tip_r = reduced.getFrameId(tip)
    rng = np.random.default_rng(11)
    for _ in range(10):
        q, qdot = ours.random_q(rng), rng.normal(size=n_joints)
        qf = pin.neutral(full)
        qf[idx_full] = q
        pin.framesForwardKinematics(full, d_full, qf)
        T_root = d_full.oMf[root_f]
        T = T_root.inverse() * d_full.oMf[tip_f]
        p, R = (np.array(v) for v in ours.fk(q))
        np.testing.assert_allclose(p.ravel(), T.translation, atol=1e-9)
        np.testing.assert_allclose(R, T.rotation, atol=1e-9)
        J_pin = pin.computeFrameJacobian(full, d_full, qf, tip_f, pin.LOCAL_WORLD_ALIGNED)[:, idx_v_full]
        R0 = T_root.rotation.T  # world axes of pinocchio -> our root frame
        J_pin = np.vstack([R0 @ J_pin[:3], R0 @ J_pin[3:]])
        np.testing.assert_allclose(np.array(ours.jac(q)), J_pin, atol=1e-9)

        qr = np.zeros(reduced.nq)
        qr[idx_red] = q
        vr = np.zeros(reduced.nv)
        vr[idx_red] = qdot
        pin.framesForwardKinematics(reduced, d_red, qr)
        np.testing.assert_allclose(d_red.oMf[tip_r].translation, p.ravel(), atol=1e-9)
        M = pin.crba(reduced, d_red, qr)
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        g = pin.computeGeneralizedGravity(reduced, d_red, qr)
        coriolis = pin.rnea(reduced, d_red, qr, vr, np.zeros(reduced.nv)) - g
        B, _, g_q, _, Nqd, *_ = (np.array(v) for v in ours.dyn(q, qdot))
        np.testing.assert_allclose(B, M[np.ix_(idx_red, idx_red)], atol=1e-9)
        np.testing.assert_allclose(g_q.ravel(), g[idx_red], atol=1e-9)
        np.testing.assert_allclose(Nqd.ravel(), coriolis[idx_red], atol=1e-9)
        qdd = rng.normal(size=n_joints)
        ar = np.zeros(reduced.nv)
        ar[idx_red] = qdd
        tau = pin.rnea(reduced, d_red, qr, vr, ar)[idx_red]
        np.testing.assert_allclose(np.array(ours.rnea(q, qdot, qdd)).ravel(), tau, atol=1e-9)


def test_urdf_joints_rejects_a_tip_not_below_the_root():
    path = find_urdf("ur_description/urdf/ur5_robot.urdf")
    if path is None:
        missing("example-robot-data's UR5 URDF not found")
    with pytest.raises(ValueError, match="not below"):
        urdf_joints(path, "wrist_1_link", "shoulder_link")
