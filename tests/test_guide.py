"""The global guide: the OCP tracks a reference through parameters only, the planned path is free
at every point with the bodies grown, the team's placements close the kinematic chain, the
optimised reference obeys the model and its bounds, no way is reported with the obstacle that
blocks it, a replan in the background is taken, and the guided closed loop stays admissible."""

from __future__ import annotations

import re

import numpy as np
import pytest

import coopmpc
from coopmpc.analysis import compute_metrics
from coopmpc.constraints import COLLISION_KINDS, obstacle_env
from coopmpc.guide import (
    FreeSpace,
    Guide,
    GuideContext,
    GuideSettings,
    NoPathError,
    Placement,
    Reference,
    kinematic_reference,
    optimise_reference,
    plan_path,
)
from coopmpc.scenario import ScenarioError


@pytest.fixture(scope="module")
def paper1():
    return coopmpc.build(coopmpc.load_scenario("paper-1"))


@pytest.fixture(scope="module")
def context(paper1):
    return GuideContext.of(paper1, GuideSettings(time_limit=5.0))


@pytest.fixture(scope="module")
def path(context, paper1):
    return plan_path(context, paper1.x0)


@pytest.fixture(scope="module")
def reference(context, path, paper1):
    return optimise_reference(context, kinematic_reference(context, path, paper1.x0), paper1.x0)


def test_regulation_is_the_reference_that_sits_at_the_goal(paper1):
    ocp = paper1.ocp()
    p_none = ocp.parameters(paper1.x0)
    ocp.set_reference(np.tile(ocp.x_des, (ocp.N + 1, 1)), np.tile(ocp.u_ref, (ocp.N, 1)))
    assert np.array_equal(ocp.parameters(paper1.x0), p_none)
    with pytest.raises(ValueError, match="shape"):
        ocp.set_reference(np.zeros((ocp.N, paper1.system.nx)))
    ocp.set_reference(None)
    assert np.array_equal(ocp.parameters(paper1.x0), p_none)


def test_the_cost_tracks_the_reference_node_by_node(paper1, rng):
    ocp = paper1.ocp()
    nx, nu, N = paper1.system.nx, paper1.system.nu, ocp.N
    X = rng.normal(size=(N + 1, nx))
    U = rng.normal(size=(N, nu))
    ocp.set_reference(X, U)
    W = rng.normal(size=(N + 1, nx))
    V = rng.normal(size=(N, nu))
    J = float(ocp.objective(ocp.layout.pack(W, V), ocp.parameters(paper1.x0)))
    Q, R = ocp.situation.Q_diag, ocp.situation.R_diag
    expected = sum(ocp.h * (Q @ (W[k] - X[k]) ** 2 + R @ (V[k] - U[k]) ** 2) for k in range(N))
    expected += (W[N] - X[N]) @ ocp.P @ (W[N] - X[N])
    assert J == pytest.approx(expected, rel=1e-12)


def test_placements_close_the_chain_and_move_the_formation(context, paper1, rng):
    placement = Placement(context, paper1.x0[:2])
    system = paper1.system
    for xy in rng.uniform(-5, 15, size=(20, 2)):
        x, residual = placement.state(xy)
        assert residual < 1e-9
        assert np.abs(np.array(system.grasp_residual(x))).max() < 1e-9
        assert np.allclose(x[[0, 1]], xy)
        assert np.allclose(x[system.m : 2 * system.m], 0.0)


def test_the_path_joins_start_and_goal_and_is_free_with_the_bodies_grown(context, path, paper1):
    system, s = paper1.system, paper1.situation
    assert np.allclose(path.xy[0], paper1.x0[:2]) and np.allclose(path.xy[-1], paper1.x_des[:2])
    assert np.max(np.linalg.norm(np.diff(path.xy, axis=0), axis=1)) <= context.settings.resolution + 1e-12
    placement = Placement(context, path.xy[0])
    cs = context.state_set
    env = obstacle_env(s.obstacle_center, s.obstacle_shape)
    collision = np.array([k in COLLISION_KINDS for k in cs.kinds])
    wanted = context.settings.inflation**2 - 1
    g_ends = np.min([cs(paper1.x0, env), cs(paper1.x_des, env)], axis=0)
    need = np.minimum(wanted, 0.5 * g_ends)
    for xy in path.xy:
        g = cs(placement.state(xy)[0], env)
        assert np.all(g[collision] >= need[collision] - 1e-9)
        assert not cs.violations(g)
    # round the sphere, not through it: every point of the object's path outside the sphere
    assert np.min(np.linalg.norm(path.xy - s.obstacle_center[0, :2], axis=1)) > 2.0
    assert path.length > np.linalg.norm(paper1.x_des[:2] - paper1.x0[:2])
    assert system.n_agents == 2


def test_the_optimised_reference_obeys_the_model_and_the_bounds(context, reference, paper1):
    assert reference.info["optimised"], reference.info["optimiser_status"]
    ocp = paper1.ocp()
    F = coopmpc.ocp.rk4_step(paper1.system.f_param, reference.h, 4)
    theta = paper1.situation.theta
    for k in range(len(reference.U)):
        x_next = np.array(F(reference.X[k], reference.U[k], theta)[0]).ravel()
        assert np.linalg.norm(x_next - reference.X[k + 1]) < 1e-6
    assert np.all(reference.U <= ocp.u_upper + 1e-9) and np.all(reference.U >= ocp.u_lower - 1e-9)
    cs = ocp.current_state_set
    env = obstacle_env(paper1.situation.obstacle_center, paper1.situation.obstacle_shape)
    for x in reference.X:
        assert not cs.violations(cs(x, env), tol=1e-6)
    assert np.allclose(reference.X[0], paper1.x0)
    assert np.linalg.norm(reference.X[-1][:4] - paper1.x_des[:4]) < 0.05


def test_the_reference_window_ends_in_regulation(reference, paper1):
    ocp = paper1.ocp()
    X, U = reference.window(reference.duration - 0.15, ocp.N, ocp.h)
    assert np.array_equal(X[-1], paper1.x_des) and np.array_equal(U[-1], reference.u_goal)
    X, U = reference.window(0.0, ocp.N, ocp.h)
    assert np.allclose(X[0], paper1.x0)


def _walled(plug: bool) -> coopmpc.Scenario:
    """paper-1 with its goal inside a ring of spheres whose one gap, on the start's side, is wide
    enough for the team, and (plug) a sphere in the gap."""
    goal = np.array([10.0, 10.0])
    angles = np.linspace(0.0, 2 * np.pi, 17, endpoint=False)
    gap = -np.pi / 2 - 2 * np.pi / 17  # the start lies below the goal
    obstacles = [
        {
            "name": f"ring{i}",
            "center": [*(goal + 7.5 * np.array([np.cos(a), np.sin(a)])), 1.0],
            "semi_axes": [2.0, 2.0, 2.0],
        }
        for i, a in enumerate(angles + gap)
        if i not in (0, 1)
    ]
    if plug:
        mid = goal + 7.5 * np.array([np.cos(gap + np.pi / 17), np.sin(gap + np.pi / 17)])
        obstacles.append({"name": "plug", "center": [*mid, 1.0], "semi_axes": [2.0, 2.0, 2.0]})
    return coopmpc.load_scenario("paper-1").with_changes({"obstacles": obstacles, "controller.guide": {}})


def test_no_way_is_said_before_the_run_with_the_obstacles_that_block_it():
    scenario = _walled(plug=True)
    problem = coopmpc.build(scenario)
    ctx = GuideContext.of(problem, problem.guide)
    with pytest.raises(NoPathError, match=r"blocks? it \(without") as err:
        plan_path(ctx, problem.x0)
    message = str(err.value)
    assert "the run was not started" in message and isinstance(err.value, ScenarioError)
    named = re.search(r": ([\w ]+?) blocks? it", message).group(1).split(" and ")
    assert named and all(n in problem.obstacle_names for n in named)
    for name in named:  # each named obstacle really is what blocks: without it a way is found
        rest = [o.model_dump() for o in scenario.obstacles if o.name != name]
        opened = coopmpc.build(scenario.with_changes({"obstacles": rest}))
        assert plan_path(GuideContext.of(opened, opened.guide), opened.x0).length > 0
    with pytest.raises(NoPathError):
        coopmpc.run_closed_loop(problem, solver="rti", duration=0.2)


def test_free_space_counts_what_stops_the_team(context, paper1):
    placement = Placement(context, paper1.x0[:2])
    space = FreeSpace(context, placement, paper1.situation.obstacle_center, [paper1.x0, paper1.x_des])
    assert not space.free(paper1.situation.obstacle_center[0, :2])
    assert space.blocked == {"sphere": 1}
    assert space.free(paper1.x0[:2])


def test_the_clock_waits_for_a_team_that_lags(paper1):
    nx, nu = paper1.system.nx, paper1.system.nu
    X = np.tile(paper1.x0, (21, 1))
    X[:, 0] += np.linspace(0.0, 10.0, 21)  # 1 m/s along x, nodes every 0.5 s
    ref = Reference(0.5, X, np.zeros((20, nu)), paper1.x_des, np.zeros(nu), 0, 1)
    ctx = GuideContext.of(paper1, GuideSettings(replan_after=0))
    guide = Guide(ctx, paper1.ocp(), ref)
    x = paper1.x0.copy()
    taus = [guide.update(x) for _ in range(10)]  # the team does not move
    assert taus[0] == pytest.approx(0.1)
    assert taus[-1] < 0.5  # waits once the reference is 0.4 m ahead
    assert np.all(np.diff(taus) >= 0)
    assert nx == X.shape[1]


def test_a_replan_in_the_background_is_taken_kinematic_first_then_optimised(paper1, reference):
    ctx = GuideContext.of(paper1, GuideSettings(replan_after=1.0))
    ocp = paper1.ocp()
    guide = Guide(ctx, ocp, reference)
    x = paper1.x0.copy()
    guide._start(x, "asked by the test")
    job = guide._job[0]
    job.process.join(timeout=300)  # both answers sent
    guide.update(x)
    assert guide._job is None
    event = guide.events[-1]
    assert event["taken"] and event["optimised"], event
    assert event["wall_kinematic"] <= event["wall_optimised"]
    kinematic, optimised = guide.references[1:]
    assert not kinematic.info["optimised"] and optimised.info["optimised"]
    assert guide.reference is optimised
    summary = guide.summary()
    assert [r["t_taken"] for r in summary["references"]] == [0.0, 0.0, 0.0]


def test_the_guided_closed_loop_stays_admissible_and_records_the_guide(tmp_path):
    sc = coopmpc.load_scenario("paper-1").with_changes({"controller.guide": {}})
    result = coopmpc.simulate(sc, solver="rti", duration=6.0, out_dir=tmp_path)
    m = compute_metrics(result)
    assert result.complete and m.violation_points == 0 and m.fallbacks == 0
    loaded = coopmpc.load_result(tmp_path)
    tau = loaded.reference_time
    assert np.all(np.isfinite(tau)) and np.all(np.diff(tau) >= 0) and tau[-1] > 4.0
    guide = loaded.meta["guide"]
    assert guide["references"][0]["optimised"] and guide["settings"]["planner"] == "rrtconnect"
    # the team moved along the planned path: away from the straight line into the sphere
    start = loaded.object_pose[0, :2]
    assert np.linalg.norm(loaded.object_pose[-1, :2] - start) > 1.0
    from coopmpc.analysis.plots import plot_result

    assert (tmp_path / "plots" / "paths_top.png") in plot_result(loaded, tmp_path / "plots")
    assert "guide" in coopmpc.analysis.metrics.format_metrics(m)


def test_the_guide_needs_a_parametric_ocp_and_the_plane():
    base = coopmpc.load_scenario("paper-1")
    with pytest.raises(ScenarioError, match="parametric"):
        coopmpc.build(base.with_changes({"controller.guide": {}, "controller.parametric": False}))
    with pytest.raises(ScenarioError, match="planner"):
        coopmpc.build(base.with_changes({"controller.guide": {"planner": "astar"}}))


def test_the_cli_refuses_a_walled_in_goal_before_the_run(tmp_path, capsys):
    import yaml

    from coopmpc.cli import main

    data = _walled(plug=True).model_dump(mode="json")
    data["controller"]["guide"] = None  # the flag turns it on
    scene = tmp_path / "walled.yaml"
    scene.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    assert main(["run", str(scene), "--guide", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no collision-free way" in err and re.search("blocks? it", err) and "not started" in err
    assert not (out / "result.npz").exists()
    data["controller"]["guide"] = {}
    scene.write_text(yaml.safe_dump(data))
    assert main(["check", str(scene)]) == 2  # check plans the way too
    assert re.search("blocks? it", capsys.readouterr().err)


def test_a_query_planned_in_its_own_process_gives_the_same_path_each_time(paper1):
    from coopmpc.guide import planned

    ctx = GuideContext.of(paper1, GuideSettings(interval=1.0))
    first, second = planned(ctx, paper1.x0), planned(ctx, paper1.x0)
    assert np.array_equal(np.asarray(first.info["path"]), np.asarray(second.info["path"]))
    assert np.array_equal(first.X, second.X)


def test_an_obstacle_moved_onto_the_reference_asks_for_a_new_guide(paper1, reference):
    ocp = paper1.ocp()
    guide = Guide(GuideContext.of(paper1, GuideSettings()), ocp, reference)
    x = paper1.x0.copy()
    guide.update(x)
    assert guide._job is None  # nothing moved
    ahead = reference.state(2.0)
    ocp.set_obstacles(centers=np.array([[ahead[0], ahead[1], 1.0]]))  # the sphere onto the way
    guide.k = Guide.CHECK_EVERY
    try:
        guide.update(x)
        assert guide._job is not None
        assert guide.events[-1]["reason"].startswith("sphere moved onto the reference")
    finally:
        guide.close()


def test_a_team_that_stops_making_progress_asks_for_a_new_guide(paper1):
    nu = paper1.system.nu
    X = np.tile(paper1.x0, (41, 1))
    X[:, 0] += np.linspace(0.0, 10.0, 41)  # 0.5 m/s along x, nodes every 0.5 s
    ref = Reference(0.5, X, np.zeros((40, nu)), paper1.x_des, np.zeros(nu), 0, 1)
    guide = Guide(GuideContext.of(paper1, GuideSettings(replan_after=1.0)), paper1.ocp(), ref)
    x = paper1.x0.copy()
    try:
        for _ in range(10):  # the first second: too early to judge
            guide.update(x)
        assert guide._job is None
        guide.update(x)
        assert guide._job is not None and guide.events[-1]["reason"].startswith("stalled")
    finally:
        guide.close()


def test_a_paced_replan_is_taken_no_earlier_than_its_planning_took(paper1, reference):
    guide = Guide(
        GuideContext.of(paper1, GuideSettings(replan_after=1.0)), paper1.ocp(), reference, paced=True
    )
    x = paper1.x0.copy()
    guide._start(x, "asked by the test")
    try:
        while guide._job is not None:
            guide.update(x)
    finally:
        guide.close()
    event = guide.events[-1]
    assert event["taken"] and event["cpu_optimised"] > 0.1
    # each answer taken at the first sample whose simulated time since the ask covers its
    # planning's CPU time (what a core of its own would take), however long it waited for it
    for key in ("kinematic", "optimised"):
        waited = event[f"t_{key}"] - event["t_asked"]
        assert event[f"cpu_{key}"] <= waited + 1e-9 < event[f"cpu_{key}"] + 2 * guide.h
    assert guide.taken_at == [0.0, event["t_kinematic"], event["t_optimised"]]


def test_a_goal_the_controller_cannot_settle_at_is_refused_with_the_row_named():
    # backoff 0.2 asks every clearance to keep h >= 0.2; the agents stand at h = 0.17 at the goal
    sc = coopmpc.load_scenario("paper-1").with_changes({"controller.backoff": 0.2, "controller.guide": {}})
    problem = coopmpc.build(sc)
    with pytest.raises(NoPathError, match=r"the goal is not inside .*clearance agent1 / agent2 is 0\.17"):
        plan_path(GuideContext.of(problem, problem.guide), problem.x0)
