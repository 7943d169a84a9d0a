"""The examples run as a user runs them (briefly, on the virtual machine)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run_example(name: str, *args: str, cwd: Path) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_realtime_loop_runs_and_reports_its_phases(tmp_path):
    out = run_example("realtime_loop.py", "--duration", "1.0", cwd=tmp_path)
    assert "ticks 10" in out and "fallbacks 0" in out
    assert "median preparation" in out and "feedback" in out
    assert "new goal" in out


def test_custom_scenario_runs(tmp_path):
    out = run_example("custom_scenario.py", "--duration", "0.3", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert "verdict" in out
    assert (tmp_path / "run" / "result.npz").exists()


def test_every_example_scenario_builds():
    import coopmpc

    files = sorted(EXAMPLES.glob("*.yaml"))
    assert files
    for path in files:
        coopmpc.build(coopmpc.load_scenario(str(path)))


def test_the_unknown_load_example_estimates_the_load(tmp_path):
    """examples/unknown-load.yaml as a user runs it: its plant differs from its model, and the
    estimator is on and already knows the mass better after a second than the model did."""
    done = subprocess.run(
        [sys.executable, "-m", "coopmpc.cli", "run", str(EXAMPLES / "unknown-load.yaml"), "--solver", "rti",
         "--duration", "1.0", "--out", str(tmp_path / "run"), "--quiet", "--no-plots"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert "mass estimate (plant's)" in done.stdout, done.stderr[-2000:]
    import coopmpc

    result = coopmpc.load_result(tmp_path / "run")
    truth = result.meta["true_parameters"][0]
    assert truth == 0.52 and abs(result.estimate[-1, 0] - truth) < abs(0.4 - truth)


def test_the_cluttered_example_plans_its_way_round(tmp_path):
    """examples/cluttered.yaml as a user runs it: the guide plans before the run, its path goes
    round the spheres (away from the straight line), and the loop tracks it."""
    done = subprocess.run(
        [sys.executable, "-m", "coopmpc.cli", "run", str(EXAMPLES / "cluttered.yaml"), "--solver", "rti",
         "--duration", "3.0", "--out", str(tmp_path / "run"), "--quiet", "--no-plots"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    import numpy as np

    import coopmpc

    result = coopmpc.load_result(tmp_path / "run")
    assert result.complete, done.stderr[-2000:]
    path = np.asarray(result.meta["guide"]["references"][0]["path"])
    start, goal = path[0], path[-1]
    d = (goal - start) / np.linalg.norm(goal - start)
    off_line = np.abs((path - start) @ np.array([-d[1], d[0]]))
    assert off_line.max() > 1.0
    assert np.all(np.diff(result.reference_time) >= 0) and result.reference_time[-1] > 2.0


def test_the_moving_obstacle_example_replans_in_the_loop(tmp_path):
    """examples/moving-obstacle.yaml: the rover meets the reference, a replan is asked from the
    loop, and its kinematic reference is taken while the loop runs on (paced by the planning's
    CPU time, so whatever else shares the machine)."""
    import coopmpc

    sc = coopmpc.load_scenario(str(EXAMPLES / "moving-obstacle.yaml"))
    result = coopmpc.simulate(sc, solver="rti", duration=12.0, out_dir=tmp_path / "run")
    assert result.complete
    replans = result.meta["guide"]["replans"]
    assert replans and replans[0]["reason"].startswith("rover moved onto the reference")
    first = replans[0]
    assert first["taken"] and first["t_kinematic"] - first["t_asked"] >= first["cpu_kinematic"]
    taken = [r["t_taken"] for r in result.meta["guide"]["references"]]
    assert taken[0] == 0.0 and taken[1] == first["t_kinematic"]


def test_every_example_sweep_loads_and_its_cases_are_scenarios():
    from coopmpc.campaign import base_data, case_data, load_sweep, sweep_cases
    from coopmpc.scenario import parse_scenario

    files = sorted((EXAMPLES / "sweeps").glob("*.yaml"))
    assert len(files) >= 3
    for path in files:
        spec, folder = load_sweep(path)
        base = base_data(spec, folder)
        cases = list(sweep_cases(spec))
        assert len(cases) == spec.size
        for case in cases[:: max(1, len(cases) // 5)]:
            scenario = parse_scenario(case_data(base, case), f"{path.name} case {case.id}")
            assert scenario.name == base["name"]
