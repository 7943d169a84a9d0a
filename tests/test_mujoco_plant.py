"""The MuJoCo plant: the team rebuilt for an independent physics engine, against our own plant.

The generated model must have each agent's dynamics (joint-space inertia, bias forces, end-effector
Jacobian) and apply the inputs as J_i^T S^T u_i; then one sample from the same state with the
same input must end where :class:`coopmpc.simulation.Plant` ends, to the 1e-6 m that stiff welds
allow, for planar and 6-DOF teams, with an off-centre load and an external wrench. Redundant
agents must stay on the model's redundancy resolution.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from helpers import Case, case, consistent_state, missing

mujoco = pytest.importorskip("mujoco")

import coopmpc  # noqa: E402
from coopmpc.mujoco_plant import OBJECT_BODY, MujocoPlant, end_effector_site, null_space_rows  # noqa: E402
from coopmpc.robots import resolve_urdf  # noqa: E402
from coopmpc.simulation import Plant  # noqa: E402
from coopmpc.system import System  # noqa: E402

H = 0.1  # the built-in scenarios' sampling period
TIAGO_URDF = "package://tiago_description/robots/tiago_no_hand.urdf"


@functools.cache
def scenario(name: str) -> Case:
    """A built-in scenario with its problem, built once for the module."""
    if name in ("tiago-3-table", "aerial-2-bar"):
        try:
            resolve_urdf(TIAGO_URDF, Path.cwd())
        except FileNotFoundError:
            missing("example-robot-data is not installed (pip install coopmpc[robots])")
    return case(name)


def problem(name: str) -> coopmpc.Problem:
    """The built-in scenario's problem."""
    return scenario(name).problem


def mujoco_plant(system: System, **options) -> MujocoPlant:
    """A MujocoPlant of the system."""
    return MujocoPlant(system, **options)


def perturbed_theta(p: coopmpc.Problem) -> np.ndarray:
    """The object with its centre of mass off its frame's origin (and, for a 6-DOF task, products
    of inertia): where the plants' handling of the load's geometry could differ."""
    theta = p.situation.theta.copy()
    if p.system.m == 6:
        theta[1:4] = [0.05, 0.02, -0.03]
        theta[7:10] = [0.01, -0.005, 0.003]
    else:  # planar: the centre of mass stays in the plane of motion
        theta[1:4] = [0.0, 0.02, 0.1]
    return theta


def along_a_trajectory(plant: Plant, x0: np.ndarray, hold: np.ndarray, rng, samples: int) -> list:
    """x0 and the states our plant reaches from it under random inputs around holding."""
    states = [x0]
    for _ in range(samples - 1):
        states.append(plant.step(states[-1], hold + rng.normal(0.0, 2.0, hold.size), 0.0, H)[1][-1])
    return states


def near_the_start(name: str, rng, samples: int) -> list:
    """Random states satisfying the grasps: the start pose moved by up to 0.1 (m, rad), object
    velocities up to 0.3 (m/s, rad/s)."""
    states = []
    for _ in range(samples):
        x, residual = consistent_state(scenario(name), rng)
        assert residual < 1e-10
        states.append(x)
    return states


def agent_dynamics(plant: MujocoPlant, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MuJoCo's (B_i, bias_i, S J_i) of agent i at its current state: joint-space inertia, Coriolis
    plus gravity forces, and the end-effector Jacobian in the task directions."""
    model, data, system = plant.model, plant.data, plant.system
    dofs = plant.joint_dofs[system.q_slices[i]]
    column = np.zeros(model.nv)
    B = np.zeros((len(dofs), len(dofs)))
    for k, dof in enumerate(dofs):
        unit = np.zeros(model.nv)
        unit[dof] = 1.0
        mujoco.mj_mulM(model, data, column, unit)
        B[:, k] = column[dofs]
    J = site_jacobian(plant, end_effector_site(system.agents[i]))
    return B, data.qfrc_bias[dofs].copy(), system.S @ J[:, dofs]


def site_jacobian(plant: MujocoPlant, site: str) -> np.ndarray:
    """6 x nv geometric Jacobian [v; omega] (world axes) of a site, MuJoCo's."""
    jacp, jacr = np.zeros((3, plant.model.nv)), np.zeros((3, plant.model.nv))
    mujoco.mj_jacSite(plant.model, plant.data, jacp, jacr, plant.model.site(site).id)
    return np.vstack([jacp, jacr])


@pytest.mark.parametrize("name", ["paper-1", "ground-4-3d", "tiago-3-table"])
def test_each_agent_has_its_chains_dynamics(name, rng):
    """Joint-list and URDF agents alike: B_i, N_i q_dot_i + g_qi and J_i as our chain's, with the
    massless frames' 1e-9 kg (TINY_MASS) as the only difference."""
    p = problem(name)
    system = p.system
    plant = mujoco_plant(system)
    plant.set_state(p.x0)
    plant.data.qvel[:] = rng.normal(0.0, 1.0, plant.model.nv)
    mujoco.mj_forward(plant.model, plant.data)
    q = p.x0[2 * system.m :]
    for i in range(system.n_agents):
        qdot = plant.data.qvel[plant.joint_dofs[system.q_slices[i]]]
        J, _, B, N, g_q, *_ = (np.array(v) for v in system.agent_terms[i](q[system.q_slices[i]], qdot))
        B_mj, bias_mj, J_mj = agent_dynamics(plant, i)
        np.testing.assert_allclose(B_mj, B, rtol=0, atol=1e-8)
        np.testing.assert_allclose(bias_mj, N @ qdot + g_q.ravel(), rtol=0, atol=1e-7)
        np.testing.assert_allclose(J_mj, J, rtol=0, atol=1e-12)


def test_inputs_are_end_effector_wrenches_and_the_push_acts_about_the_object_origin(rng):
    """qfrc of the motors = sum_i J_i^T S^T u_i (MuJoCo's Jacobian at the end-effector) on the
    joints and, on the object's free joint, the wrench theta[10:16] about its frame's origin."""
    p = problem("ground-4-3d")
    system = p.system
    plant = mujoco_plant(system, theta=perturbed_theta(p))
    plant.set_state(p.x0)
    u, wrench = rng.normal(0.0, 5.0, system.nu), rng.normal(0.0, 5.0, 6)
    plant.data.ctrl[:] = np.concatenate([u, wrench])
    mujoco.mj_forward(plant.model, plant.data)
    expected = site_jacobian(plant, "object/origin").T @ wrench
    for i, agent in enumerate(system.agents):
        u_i = u[i * system.m : (i + 1) * system.m]
        expected += site_jacobian(plant, end_effector_site(agent)).T @ system.S.T @ u_i
    np.testing.assert_allclose(plant.data.qfrc_actuator, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name, along, near", [("paper-1", 3, 2), ("paper-2", 1, 1), ("ground-4-3d", 1, 2)])
def test_one_sample_agrees_with_our_plant(name, along, near, rng):
    """From states along a trajectory and random ones near the start, with random inputs around
    holding and a random push on an off-centre load: the object's pose to 1e-6 (m, rad), its
    velocity and the joints to 1e-5, at every recorded point."""
    p = problem(name)
    system, m = p.system, p.system.m
    theta = perturbed_theta(p)
    ours, theirs = Plant(system, theta=theta), mujoco_plant(system, theta=theta)
    hold = system.holding_wrench(p.x0, theta)
    for x in along_a_trajectory(ours, p.x0, hold, rng, along) + near_the_start(name, rng, near):
        u, push = hold + rng.normal(0.0, 2.0, hold.size), rng.normal(0.0, 1.0, 6)
        ours.theta[10:16] = theirs.theta[10:16] = push
        ts_ours, xs_ours = ours.step(x, u, 0.0, H)
        ts, xs = theirs.step(x, u, 0.0, H)
        np.testing.assert_allclose(ts, ts_ours, rtol=0, atol=1e-15)
        np.testing.assert_allclose(xs[:, :m], xs_ours[:, :m], rtol=0, atol=1e-6)
        np.testing.assert_allclose(xs[:, m : 2 * m], xs_ours[:, m : 2 * m], rtol=0, atol=1e-5)
        np.testing.assert_allclose(xs[:, 2 * m :], xs_ours[:, 2 * m :], rtol=0, atol=1e-5)


def test_the_holding_wrench_holds_the_object_and_the_welds_hold_the_grasps():
    p = problem("paper-1")
    system = p.system
    plant = mujoco_plant(system, theta=p.situation.theta)
    _, xs = plant.step(p.x0, system.holding_wrench(p.x0, p.situation.theta), 0.0, H)
    assert np.abs(xs[:, : system.m] - p.x0[: system.m]).max() < 1e-6
    residuals = np.array([np.array(system.grasp_residual(x)).ravel() for x in xs])
    assert np.abs(residuals).max() < 1e-6


def test_it_continues_from_the_state_it_returned_and_restarts_from_any_other(rng):
    """Two samples in a row are one of twice the length (the plant kept its own state); a state
    it did not return restarts it from that state."""
    p = problem("paper-1")
    system = p.system
    u = system.holding_wrench(p.x0) + rng.normal(0.0, 2.0, system.nu)
    plant = mujoco_plant(system, timestep=1e-4)
    ts_first, first = plant.step(p.x0, u, 0.0, H)
    ts_second, second = plant.step(first[-1].copy(), u, H, H)
    ts_both, both = mujoco_plant(system, timestep=1e-4, record=20).step(p.x0, u, 0.0, 2 * H)
    np.testing.assert_allclose(np.concatenate([ts_first, ts_second]), ts_both, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.vstack([first, second]), both, rtol=0, atol=1e-12)
    _, again = plant.step(p.x0, u, 0.0, H)
    np.testing.assert_array_equal(again, first)


def test_the_load_is_fixed_at_construction():
    p = problem("paper-1")
    plant = mujoco_plant(p.system)
    plant.theta[0] *= 1.3
    with pytest.raises(ValueError, match="fixed at construction"):
        plant.step(p.x0, p.system.holding_wrench(p.x0), 0.0, H)


def test_contacts_are_off_unless_asked_for():
    """ground-4-3d's bounding ellipsoids reach below its bases: with contacts and a floor they
    touch it; by default nothing collides."""
    p = problem("ground-4-3d")
    for contacts, expected in ((False, 0), (True, p.system.n_agents)):
        plant = mujoco_plant(p.system, contacts=contacts, floor=True, record=1, timestep=1e-4)
        plant.step(p.x0, p.system.holding_wrench(p.x0), 0.0, 0.001)
        touching = {plant.model.geom(c.geom[k]).name for c in plant.data.contact for k in (0, 1)}
        assert plant.data.ncon == expected and OBJECT_BODY + "/bounds" not in touching


def test_a_diverged_simulation_raises_and_the_plant_restarts(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working folder
    p = problem("paper-1")
    plant = mujoco_plant(p.system, timestep=1e-4)
    with pytest.raises(RuntimeError, match="diverged"):
        plant.step(p.x0, np.full(p.system.nu, 1e300), 0.0, H)
    _, xs = plant.step(p.x0, p.system.holding_wrench(p.x0), 0.0, H)
    assert np.abs(xs[-1, : p.system.m] - p.x0[: p.system.m]).max() < 1e-6


def test_a_scenario_runs_on_mujoco_as_on_our_plant():
    """plant.engine: mujoco in a scenario: the closed loop runs on MujocoPlant, and one second of
    paper-1 ends where the run on our own plant ends (the controller sees the same states to the
    welds' compliance, so it decides the same inputs)."""
    sc = coopmpc.load_scenario("paper-1")
    ours = coopmpc.simulate(sc, solver="rti", duration=1.0)
    theirs = coopmpc.simulate(sc.with_changes({"plant.engine": "mujoco"}), solver="rti", duration=1.0)
    assert theirs.meta["complete"] and theirs.meta["scenario"]["plant"]["engine"] == "mujoco"
    assert np.max(np.abs(theirs.object_pose - ours.object_pose)) < 1e-4
    assert np.max(np.abs(theirs.grasp_residual)) < 1e-5


def null_space_speed(plant: MujocoPlant) -> float:
    """The largest null-space velocity |A_i q_dot_i| of MuJoCo's redundant agents, relative to
    their largest joint speed (A_i from our chains' Jacobian at MuJoCo's joints)."""
    system, data = plant.system, plant.data
    worst = 0.0
    q = data.qpos[plant.joint_qpos]
    for i, agent in enumerate(system.agents):
        dofs = plant.joint_dofs[system.q_slices[i]]
        terms = system.agent_terms[i](q[system.q_slices[i]], np.zeros(len(dofs)))
        J, B = np.asarray(terms[0]), np.asarray(terms[2])
        A = null_space_rows(J, np.asarray(agent.resolution_weight(B)))
        qdot = data.qvel[dofs]
        worst = max(worst, float(np.abs(A @ qdot).max() / np.abs(qdot).max()))
    return worst


@pytest.mark.parametrize(
    "name, pose, rates",
    # pose in m and rad, rates (velocities and joints) in m/s, rad/s, m, rad: the welds'
    # compliance, and for TIAGo's light wrist (4e-6 kg m^2) MuJoCo's softness of constraints
    # on it, which lets its grasps give by 0.4 mm under the table
    [("aerial-2-bar", 1e-5, 1e-4), ("tiago-3-table", 1e-3, 5e-2)],
)
def test_redundant_agents_stay_on_their_resolution_and_agree_with_our_plant(name, pose, rates, rng):
    """Agents with more joints than the task has coordinates: MuJoCo's null-space constraints
    keep their null-space velocity below 1 % of their joint speeds, and samples from the
    model's states under random inputs around holding end where our plant ends."""
    p = problem(name)
    system, m = p.system, p.system.m
    assert max(system.nq_agent) > m
    ours, theirs = Plant(system), mujoco_plant(system, timestep=1e-4)
    hold = system.holding_wrench(p.x0)
    x = p.x0
    for k in range(2):
        u = hold + rng.normal(0.0, 2.0, hold.size)
        _, xs_ours = ours.step(x, u, k * H, H)
        _, xs = theirs.step(x, u, k * H, H)
        assert null_space_speed(theirs) < 1e-2
        np.testing.assert_allclose(xs[:, :m], xs_ours[:, :m], rtol=0, atol=pose)
        np.testing.assert_allclose(xs[:, m:], xs_ours[:, m:], rtol=0, atol=rates)
        x = xs_ours[-1]


def test_a_redundant_team_builds_with_the_mujoco_engine():
    sc = coopmpc.load_scenario("aerial-2-bar")
    scenario("aerial-2-bar")  # skips without example-robot-data
    assert coopmpc.build(sc.with_changes({"plant.engine": "mujoco"})).plant.engine == "mujoco"
