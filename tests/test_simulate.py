"""Closed loop: the result file's layout and contents, interruption and failure handling."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import case

from coopmpc import load_result, simulate
from coopmpc.simulation import Plant

RECORD = 10


@pytest.fixture(scope="module")
def scenario():
    return case("paper-1")


@pytest.fixture(scope="module")
def short_run(scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    result = simulate(scenario.problem, duration=0.5, out_dir=out)
    return result, out


def test_result_file_layout(short_run, scenario):
    result, out = short_run
    loaded = load_result(out)
    system = scenario.system
    S = 5
    K = 1 + S * RECORD
    shapes = {
        "t": (K,),
        "x": (K, system.nx),
        "object_pose": (K, 6),
        "object_velocity": (K, 6),
        "q": (K, system.nq),
        "ee_pose": (K, 2, 6),
        "t_sample": (S,),
        "u": (S, system.nu),
        "solve_time": (S,),
        "solver_status": (S,),
        "fallback": (S,),
        "body_center": (K, 3, 3),
        "body_shape": (K, 3, 3, 3),
        "obstacle_center": (K, 1, 3),
        "obstacle_shape": (K, 1, 3, 3),
        "constraint": (K, len(scenario.state_set.names)),
        "det_JJt": (K, 2),
        "qdot": (K, system.nq),
        "x_des": (S, system.nx),
    }
    for name, shape in shapes.items():
        assert getattr(loaded, name).shape == shape, name
    assert loaded.complete and loaded.meta["status"] == "complete"
    assert loaded.meta["body_kinds"] == ["agent", "agent", "object"]
    assert loaded.meta["body_names"] == ["agent1", "agent2", "object"]
    assert loaded.meta["scenario"]["name"] == "paper-1"
    assert loaded.meta["solver"] == "ipopt"
    np.testing.assert_allclose(np.diff(loaded.t), 0.1 / RECORD, atol=1e-9)
    # loadable with NumPy alone
    with np.load(out / "result.npz") as raw:
        meta = json.loads(str(raw["meta"]))
        assert meta["q_layout"]["agent1"] == ["base_x", "base_y", "a1", "a2"]


def test_recorded_geometry_matches_the_model(short_run, scenario):
    result, _ = short_run
    system = scenario.system
    for k in (0, len(result.t) // 2, len(result.t) - 1):
        c, P, _ = system.bodies(result.x[k])
        np.testing.assert_allclose(result.body_center[k], np.array(c), atol=1e-12)
        np.testing.assert_allclose(result.body_shape[k].reshape(-1, 3), np.array(P), atol=1e-12)
        np.testing.assert_allclose(result.ee_pose[k], np.array(system.ee_pose(result.q[k])), atol=1e-12)
        np.testing.assert_allclose(result.object_pose[k, :4], result.x[k, :4])
        np.testing.assert_allclose(result.object_pose[k, 4:], 0)


def test_plant_keeps_the_grasp_rigid_and_inputs_in_bounds(short_run, scenario):
    result, _ = short_run
    system = scenario.system
    r = np.array(system.grasp_residual.map(len(result.t))(result.x.T))
    assert np.abs(r).max() < 1e-8
    assert np.abs(result.u).max() <= 10.0
    assert np.all(np.isfinite(result.u))


def test_plant_is_independent_of_the_prediction_model(scenario):
    """The plant is adaptive and accurate: halving its tolerance changes nothing visible."""
    system = scenario.system
    x = scenario.x0.copy()
    x[4:8] = [0.5, 0.5, 0.0, 0.2]
    u = system.holding_wrench(x) + 2.0
    _, a = Plant(system).step(x, u, 0.0, 0.1)
    _, b = Plant(system, rtol=1e-12, atol=1e-12).step(x, u, 0.0, 0.1)
    np.testing.assert_allclose(a, b, atol=1e-8)


def test_interrupted_run_leaves_a_valid_incomplete_result(scenario, tmp_path):
    def interrupt(p):
        if p.step == 3:
            raise KeyboardInterrupt

    result = simulate(scenario.problem, duration=1.0, out_dir=tmp_path, progress=interrupt)
    loaded = load_result(tmp_path)
    assert not loaded.complete and loaded.meta["status"] == "interrupted"
    assert len(loaded.t_sample) == 3 and len(loaded.t) == 1 + 3 * RECORD
    assert result.meta["samples_done"] == 3


def test_failing_run_leaves_a_valid_incomplete_result(scenario, tmp_path, monkeypatch):
    calls = {"n": 0}
    original = Plant.step

    def flaky(self, x, u, t0, h):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("plant integration failed (test)")
        return original(self, x, u, t0, h)

    monkeypatch.setattr(Plant, "step", flaky)
    simulate(scenario.problem, duration=1.0, out_dir=tmp_path)
    loaded = load_result(tmp_path)
    assert not loaded.complete
    assert loaded.meta["status"].startswith("failed: RuntimeError")
    assert len(loaded.t) == 1 + RECORD


def test_load_result_rejects_a_foreign_file(tmp_path):
    np.savez(tmp_path / "result.npz", t=np.zeros(3))
    with pytest.raises(ValueError, match="not a coopmpc result"):
        load_result(tmp_path)


def test_the_torque_input_set_is_recorded_and_audited():
    """input_set: torque bounds J_i^T u_i instead of u: the run records the torques and their
    bounds, keeps them, and the audit counts one pushed past its bound."""
    from coopmpc import Problem, build, load_scenario
    from coopmpc.analysis import compute_metrics
    from coopmpc.result import Result

    problem: Problem = build(load_scenario("paper-2").with_changes({"controller.input_set": "torque"}))
    result = simulate(problem, solver="rti", duration=0.3)
    assert result.torque.shape == (3, problem.system.nq)
    assert (result.u_upper == np.inf).all() and (result.torque_upper == 10).all()
    assert compute_metrics(result).u_bound_violations == 0
    arrays = {k: v.copy() for k, v in result.arrays.items()}
    arrays["torque"][1, 2] = 10.5
    assert compute_metrics(Result(arrays, result.meta)).u_bound_violations == 1
