"""Runtime parameters: one build, many situations.

The goal, the obstacles, the load, the weights and the bounds are parameters of the
generated code, not constants: a sweep compiles each function once, the parametric
problem gives the same closed loop as one with the situation compiled in, a goal set
while running equals a problem built for that goal, and moving obstacles are predicted
along the horizon.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import Case, case

import coopmpc
from coopmpc.constraints import obstacle_env
from coopmpc.controller import Controller
from coopmpc.solvers import make_backend


def sweep_cases() -> list[dict]:
    """paper-1 over 5 obstacle positions, 3 goals and 3 object masses (45 situations)."""
    cases = []
    for dx in (-1.0, -0.5, 0.0, 0.5, 1.0):
        for goal in ([10.0, 10.0], [9.0, 10.5], [10.5, 9.0]):
            for mass in (0.3, 0.4, 0.5):
                cases.append(
                    {
                        "obstacles.0.center": [5.0 + dx, 5.0 - dx, 1.0],
                        "object_pose_des": [*goal, 0.907106781187, 1.570796326795],
                        "agents.0.q_des": "auto",
                        "agents.1.q_des": "auto",
                        "object.mass": mass,
                    }
                )
    return cases


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One compiled-code cache for this module's compiled runs (they share paper-1's structure)."""
    folder = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("COOPMPC_CACHE", str(folder))
        yield folder


def test_a_sweep_compiles_each_function_once(cache):
    """45 situations of paper-1 with the compiled rti back-end: the cache holds the same files
    after the first case as after the last, and every case solves."""
    tmp_path = cache
    base = coopmpc.load_scenario("paper-1")
    after_first = None
    for changes in sweep_cases():
        problem = coopmpc.build(base.with_changes(changes))
        # waiting for the compiler: the first case's 0.2 s would end before it (the files counted)
        options = {"compile": True, "wait_for_compiler": True}
        result = coopmpc.simulate(problem, solver="rti", duration=0.2, solver_options=options)
        assert result.complete and not result.fallback.any(), result.solver_status
        files = sorted(p.name for p in tmp_path.iterdir())
        if after_first is None:
            after_first = files
            assert any(name.endswith(".so") for name in files), "nothing was compiled"
        assert files == after_first


@pytest.mark.parametrize(
    "changes",
    [
        {"obstacles.0.center": [5.5, 4.5, 1.0]},
        {
            "object_pose_des": [9.0, 10.5, 0.907106781187, 1.570796326795],
            "agents.0.q_des": "auto",
            "agents.1.q_des": "auto",
        },
        {"object.mass": 0.5, "object.com": [0.0, 0.0, 0.05]},
    ],
    ids=["obstacle", "goal", "load"],
)
def test_parametric_closed_loop_equals_the_one_built_with_constants(changes):
    """The same situation, once as runtime parameters and once compiled in as constants
    (``controller.parametric: false``): the closed loops agree to 1e-9."""
    scenario = coopmpc.load_scenario("paper-1").with_changes(changes)
    constant = scenario.with_changes({"controller.parametric": False})
    a = coopmpc.simulate(scenario, solver="rti", duration=1.5)
    b = coopmpc.simulate(constant, solver="rti", duration=1.5)
    assert a.complete and b.complete and not a.fallback.any()
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)


def test_a_constant_problem_refuses_a_new_situation():
    ocp = Case(coopmpc.load_scenario("paper-1").with_changes({"controller.parametric": False})).ocp()
    with pytest.raises(ValueError, match="compiled in"):
        ocp.set_parameters(Q_diag=np.full(16, 5.0))


def test_set_goal_equals_a_problem_built_for_that_goal():
    """Goal, joints by inverse kinematics, holding wrench and Riccati P of set_goal are those of
    a problem built from the scenario with that goal (the whole parameter vector agrees)."""
    goal = [8.0, 6.0, 0.907106781187, 1.570796326795]
    ocp = case("paper-1").ocp()
    version = ocp.version
    ocp.set_goal(goal)
    assert ocp.version > version
    rebuilt = Case(
        coopmpc.load_scenario("paper-1").with_changes(
            {"object_pose_des": goal, "agents.0.q_des": "auto", "agents.1.q_des": "auto"}
        )
    ).ocp()
    x = rebuilt.x_des + 0.01
    np.testing.assert_allclose(ocp.parameters(x), rebuilt.parameters(x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ocp.lbg, rebuilt.lbg)
    np.testing.assert_allclose(ocp.ubg, rebuilt.ubg)


def test_an_unreachable_goal_is_refused_with_the_reason():
    ocp = case("paper-1").ocp()
    with pytest.raises(ValueError, match="cannot be held by the grasps"):
        ocp.set_goal([10.0, 10.0, 5.0, 1.570796326795])  # 4 m above the arms' reach


def test_goal_change_while_running_turns_the_team_without_a_rebuild(cache):
    """rti at t = 1 s gets a new goal through the controller: the next solves succeed, the
    goal recorded in the result switches, and no file is added to the compiled cache."""
    tmp_path = cache
    problem = case("paper-1").problem
    goal = np.array([8.0, 6.0, 0.907106781187, 1.570796326795])

    def operator(p):
        if p.step == 10:
            p.controller.set_goal(goal)
            operator.cache = sorted(tmp_path.iterdir())

    result = coopmpc.simulate(
        problem, solver="rti", duration=2.0, progress=operator, solver_options={"compile": True}
    )
    assert result.complete and not result.fallback.any()
    np.testing.assert_allclose(result.x_des[:10, :4], np.tile(problem.x_des[:4], (10, 1)))
    np.testing.assert_allclose(result.x_des[10:, :4], np.tile(goal, (10, 1)))
    assert sorted(tmp_path.iterdir()) == operator.cache
    assert compute_violations(result) == 0


def compute_violations(result) -> int:
    from coopmpc.analysis import compute_metrics

    return compute_metrics(result).violation_points


def substep_ends_only(name: str = "paper-1", **changes: object) -> Case:
    """A built-in scenario with its path constraints at the substep ends only (no midpoints):
    the first check point's rows are then the whole state set's."""
    return Case(coopmpc.load_scenario(name).with_changes({"controller.check_midpoints": False, **changes}))


def test_set_parameters_changes_bounds_and_weights_and_rejects_unknown_names():
    ocp = substep_ends_only().ocp()
    ocp.set_parameters(u_max=np.full(8, 5.0), Q_diag=np.full(16, 1.0), backoff=0.05)
    u0 = ocp.layout.u_index(0)
    np.testing.assert_array_equal(ocp.ubw[u0], 5.0)
    assert ocp.parameters(ocp.x_des)[ocp.params["Q"]].max() == 1.0
    rows = [k for k, n in enumerate(ocp.state_set.names) if n.endswith("speed bound")]
    lo, hi = ocp.interval_bounds(ocp.situation.limits.backoff)
    np.testing.assert_allclose(hi[rows], 0.95)  # speed bounds 1, tightened by the new backoff
    with pytest.raises(ValueError, match="unknown parameters"):
        ocp.set_parameters(mass=1.0)
    with pytest.raises(ValueError, match="u_max needs 8 entries"):
        ocp.set_parameters(u_max=[1.0])


def test_a_state_margin_alone_moves_the_bounds_as_a_full_update_does():
    """The error margin changes at every sample and takes a short path (the state rows' bounds
    only): it must give what the full update of the situation gives."""
    from dataclasses import replace

    quick, full = substep_ends_only().ocp(), substep_ends_only().ocp()
    rng = np.random.default_rng(0)
    for _ in range(3):
        margin = rng.uniform(0.0, 2.0, len(quick.state_set.names))  # beyond the cap in places
        version = quick.version
        quick.set_parameters(state_margin=margin)
        s = full.situation
        full.set_situation(replace(s, state_margin=margin, limits=replace(s.limits)))  # new limits: all anew
        assert quick.version == version + 1
        np.testing.assert_array_equal(quick.lbg, full.lbg)
        np.testing.assert_array_equal(quick.ubg, full.ubg)
        np.testing.assert_array_equal(quick.parameters(quick.x_des), full.parameters(full.x_des))
        for a, b in zip(quick.interval_bounds(0.01), full.interval_bounds(0.01), strict=True):
            np.testing.assert_array_equal(a, b)
    rows = [k for k, n in enumerate(quick.state_set.names) if n.endswith("speed bound")]
    _, hi = quick.interval_bounds(0.0)
    assert np.all(hi[rows] >= 0.5 - 1e-12)  # a speed bound of 1 keeps half its room at most


def test_moving_obstacles_are_predicted_along_the_horizon():
    """The first interval's rows (what rti checks) meet the obstacle where it will be then."""
    sc = substep_ends_only(**{"obstacles.0.velocity": [0.3, -0.2, 0.0]})
    ocp = sc.ocp()
    x = sc.x0
    u = sc.system.holding_wrench(x)
    c = np.array(ocp.interval_constraints()(x, u, ocp.parameters(x))).ravel()
    F = ocp.F(x, u, ocp.situation.theta)
    states = [np.array(F[1])[:, 0], np.array(F[0]).ravel()]  # the substep and the end of the interval
    n = len(ocp.state_set.names)
    for j, xs in enumerate(states):
        tau = (j + 1) * ocp.h / len(states)
        center = ocp.situation.obstacle_center + tau * ocp.situation.obstacle_velocity
        expected = ocp.state_set(xs, obstacle_env(center, ocp.situation.obstacle_shape))
        np.testing.assert_allclose(c[j * n : (j + 1) * n], expected, rtol=1e-12, atol=1e-12)


def test_a_moving_obstacle_moves_in_the_world_and_in_the_record():
    sc = coopmpc.load_scenario("paper-1").with_changes({"obstacles.0.velocity": [0.0, -0.2, 0.0]})
    result = coopmpc.simulate(sc, solver="rti", duration=1.0)
    assert result.complete and not result.fallback.any()
    expected = np.array([5.0, 5.0, 1.0]) + np.outer(result.t, [0.0, -0.2, 0.0])
    np.testing.assert_allclose(result.obstacle_center[:, 0], expected, atol=1e-12)
    assert compute_violations(result) == 0


def test_simulate_runs_again_and_shows_its_signature():
    import inspect

    problem = case("paper-2").problem
    for _ in range(2):
        assert coopmpc.simulate(problem, solver="rti", duration=0.1).complete
    params = inspect.signature(coopmpc.simulate).parameters
    assert list(params)[:4] == ["scenario", "solver", "duration", "out_dir"]
    assert "Scenario" in coopmpc.simulate.__doc__ or "scenario" in coopmpc.simulate.__doc__


def test_controller_setters_reach_the_ocp():
    ocp = case("paper-1").ocp()
    ctrl = Controller(ocp, make_backend("ipopt", ocp))
    ctrl.set_obstacles(centers=[[4.0, 6.0, 1.0]])
    np.testing.assert_array_equal(ocp.situation.obstacle_center, [[4.0, 6.0, 1.0]])
    ctrl.set_parameters(gamma=0.2)
    assert ocp.parameters(ocp.x_des)[ocp.params["gamma"]][0] == 0.2
