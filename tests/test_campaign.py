"""Campaigns: cases drawn and swept as specified, run on Dask, isolated, resumable, compiled once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("dask.distributed")  # the campaign extra (in .[test])

from coopmpc.campaign import (  # noqa: E402
    Axis,
    Case,
    SweepSpec,
    base_data,
    case_data,
    execute_case,
    failure_kind,
    load_campaign,
    load_sweep,
    run_campaign,
    structure_key,
    sweep_cases,
    wilson_interval,
)
from coopmpc.scenario import ScenarioError  # noqa: E402

SPHERE_ON_THE_START = [0.0, -2.0, 1.0]  # paper-1's object starts at (0, -2.2, 0.9)


def _spec(**fields) -> SweepSpec:
    return SweepSpec.model_validate({"scenario": "paper-1", "solver": "rti", **fields})


def test_cases_are_the_grid_times_the_draws_seeded_and_within_their_distributions():
    spec = _spec(
        draws=3,
        seed=7,
        axes=[
            {"field": "controller.horizon", "values": [0.2, 0.3]},
            {"field": "obstacles.0.center", "uniform": [[3, 3, 1], [7, 8, 1]]},
            {"field": "plant.object.mass", "normal": [0.4, 0.01]},
            {"field": "obstacles.0.semi_axes", "choice": [[1, 1, 1], [2, 2, 2]]},
        ],
    )
    cases = list(sweep_cases(spec))
    assert spec.size == len(cases) == 6
    assert [c.id for c in cases] == [f"{k:05d}" for k in range(6)]
    assert [c.changes["controller.horizon"] for c in cases] == [0.2] * 3 + [0.3] * 3
    centres = np.array([c.changes["obstacles.0.center"] for c in cases])
    assert np.all(centres >= [3, 3, 1]) and np.all(centres <= [7, 8, 1])
    assert len({tuple(c) for c in centres}) == 6  # every draw its own
    assert all(c.changes["obstacles.0.semi_axes"] in ([1, 1, 1], [2, 2, 2]) for c in cases)
    assert [c.changes for c in sweep_cases(spec)] == [c.changes for c in cases]  # seeded
    other = _spec(**{**spec.model_dump(), "seed": 8})
    assert [c.changes for c in sweep_cases(other)] != [c.changes for c in cases]


def test_a_bad_spec_is_refused_naming_the_field(tmp_path):
    with pytest.raises(ValueError, match="exactly one of values"):
        Axis(field="plant.object.mass", values=[1], uniform=[0, 1])
    with pytest.raises(ValueError, match="low <= high"):
        Axis(field="plant.object.mass", uniform=[1, 0])
    with pytest.raises(ValueError, match="two numbers or two lists"):
        Axis(field="obstacles.0.center", uniform=[[0, 0, 0], [1, 1]])
    with pytest.raises(ValueError, match="repeats identical cases"):
        _spec(draws=5, axes=[{"field": "plant.object.mass", "values": [0.3]}])
    spec_file = tmp_path / "sweep.yaml"
    spec_file.write_text(yaml.safe_dump({"scenario": "paper-1", "axis": []}))
    with pytest.raises(ScenarioError, match="axis"):
        load_sweep(spec_file)
    spec = _spec(axes=[{"field": "obstacles.3.center", "values": [[1, 1, 1]]}])
    with pytest.raises(ScenarioError, match="obstacles.3"):
        case_data(base_data(spec, tmp_path), next(sweep_cases(spec)))


def test_the_structure_key_separates_what_is_compiled_from_the_situation(tmp_path):
    base = base_data(_spec(), tmp_path)
    key = structure_key(base)
    runtime = {
        "obstacles.0.center": [4, 4, 1],
        "obstacles.0.semi_axes": [1, 1, 1],
        "plant.object.mass": 0.5,
        "object_pose_des": [9, 9, 0.907106781187, 1.570796326795],
        "controller.duration": 5,
    }
    assert structure_key(case_data(base, Case("0", runtime))) == key
    for structural in ({"controller.horizon": 0.5}, {"object.body.semi_axes": [0.2, 0.2, 0.6]}):
        assert structure_key(case_data(base, Case("0", structural))) != key


def test_the_wilson_interval_holds_the_rate_and_narrows_with_more_cases(rng):
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)  # the textbook value for 0 of 10
    for _ in range(50):
        n = int(rng.integers(1, 500))
        k = int(rng.integers(0, n + 1))
        low, high = wilson_interval(k, n)
        assert 0 <= low <= k / n <= high <= 1
        low4, high4 = wilson_interval(4 * k, 4 * n)
        assert high4 - low4 < high - low


def test_failure_kinds_count_reasons_without_their_numbers():
    a = failure_kind("not reached", "first fallback at t = 1.3 s: Infeasible; nearest: agent1 (2 %)")
    b = failure_kind("not reached", "first fallback at t = 12.0 s: Infeasible; nearest: agent2 (9 %)")
    assert a == b == "not reached: first fallback at t = # s: Infeasible"
    assert failure_kind("reached", "") == "reached"


def test_a_case_past_its_time_limit_or_crashing_is_a_verdict_not_an_exception(tmp_path):
    base = base_data(_spec(), tmp_path)
    slow = {"id": "00000", "scenario": base, "solver": "ipopt", "duration": 80.0}
    row = execute_case(slow, time_limit=2.0)
    assert row["verdict"] == "timeout" and "case_time_limit = 2 s" in row["reason"]
    assert 2.0 <= row["wall_time"] < 30
    broken = {"id": "00001", "scenario": base, "solver": "no-such-solver", "duration": 0.2}
    row = execute_case(broken, time_limit=120.0)
    assert row["verdict"] == "crashed" and "unknown solver 'no-such-solver'" in row["reason"]


def test_a_local_campaign_compiles_once_records_every_case_and_resumes(tmp_path, monkeypatch):
    """Two workers; the sphere on the start in half the cases (invalid: recorded with the
    reason); compiled code for the cases' one structure built once before they start."""
    monkeypatch.setenv("COOPMPC_CACHE", str(tmp_path / "cache"))  # empty: everything compiles
    spec = _spec(
        duration=0.5,
        draws=2,
        solver_options={"compile": True},
        changes={"controller.horizon": 0.1},  # one interval: a quick compile
        axes=[
            {"field": "obstacles.0.center", "values": [[5, 5, 1], SPHERE_ON_THE_START]},
            {"field": "plant.object.mass", "uniform": [0.32, 0.48]},
        ],
    )
    out = tmp_path / "campaign"
    summary = run_campaign(spec, tmp_path, out, workers=2, progress=False)
    table = load_campaign(out)
    assert len(table) == 4 and summary["finished"] == 4
    assert list(table["verdict"]) == ["not reached", "not reached", "invalid", "invalid"]  # 0.5 s
    assert all("initial state: clearance agent1 / sphere" in r for r in table["reason"][2:])
    assert list(table["samples"][:2]) == [5, 5]
    assert {"obstacles.0.center[0]", "plant.object.mass", "solve_time_p95", "wall_time"} <= set(table)
    assert np.all((table["plant.object.mass"] >= 0.32) & (table["plant.object.mass"] <= 0.48))
    record = json.loads((out / "campaign.json").read_text())
    compiled = record["sessions"][0]["warm_up"][0]["compiled"]
    assert len(compiled) == len(set(compiled))  # each function once, before the cases:
    assert {"coopmpc_lin", "coopmpc_res", "nlp_jac_g", "nlp_g"} <= set(compiled)  # rti's and its rescue's
    assert "nlp_hess_l" not in compiled  # not the rescue's exact-Hessian retry: a case that needs it
    assert "stop_interval" in compiled  # and the controller's own: the error margin's prediction
    # the cases load rti's two functions (its rescue only when a sample needs it), compiling nothing
    assert list(table["compiles"][:2]) == [0, 0] and all(table["cache_hits"][:2] >= 2)
    assert summary["compiles_during_cases"] == 0
    assert (out / "outcome.png").stat().st_size > 0 and "reached the goal" in (
        out / "summary.txt"
    ).read_text()

    again = run_campaign(spec, tmp_path, out, workers=2, progress=False)  # resumed: nothing left
    record = json.loads((out / "campaign.json").read_text())
    assert again["finished"] == 4 and record["sessions"][1]["cases_run"] == 0
    with pytest.raises(ScenarioError, match="another sweep spec"):
        run_campaign(_spec(**{**spec.model_dump(), "seed": 1}), tmp_path, out, progress=False)

    row = out / "cases" / "00001.json"  # damaged: moved aside, its case run again, nothing else
    row.write_text(row.read_text()[:30])
    run_campaign(spec, tmp_path, out, workers=1, progress=False)
    record = json.loads((out / "campaign.json").read_text())
    assert record["sessions"][2]["cases_run"] == 1 and row.with_name("00001.json.damaged").exists()
    assert list(load_campaign(out)["verdict"]) == list(table["verdict"])
    (out / "campaign.json").write_text("{")
    with pytest.raises(ScenarioError, match="campaign.json is damaged"):
        run_campaign(spec, tmp_path, out, progress=False)


def _dask(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "distributed.cli." + args[0], *args[1:]],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: killed whole, with its cases
    )


def test_a_campaign_on_a_running_scheduler_finishes_when_a_worker_is_killed(tmp_path):
    address_file = tmp_path / "scheduler.json"
    scheduler = _dask(
        "dask_scheduler",
        "--scheduler-file",
        str(address_file),
        "--port",
        "0",
        "--dashboard-address",
        ":0",
        log=tmp_path / "scheduler.log",
    )
    workers = []
    try:
        for _ in range(120):
            if address_file.exists():
                break
            time.sleep(0.5)
        address = json.loads(address_file.read_text())["address"]
        start = time.monotonic()
        for i in range(2):
            workers.append(
                _dask(
                    "dask_worker",
                    "--scheduler-file",
                    str(address_file),
                    "--nworkers",
                    "1",
                    "--nthreads",
                    "1",
                    log=tmp_path / f"worker{i}.log",
                )
            )
        logs = [tmp_path / f"worker{i}.log" for i in range(2)]
        while not all("Registered to" in p.read_text() for p in logs) and time.monotonic() < 120 + start:
            time.sleep(0.2)
        spec = {
            "scenario": "paper-1",
            "solver": "rti",
            "duration": 1.0,
            "draws": 6,
            "axes": [{"field": "plant.object.mass", "uniform": [0.32, 0.48]}],
        }
        (tmp_path / "sweep.yaml").write_text(yaml.safe_dump(spec))
        out = tmp_path / "out"
        sweep = subprocess.Popen(
            [sys.executable, "-m", "coopmpc.cli", "sweep", str(tmp_path / "sweep.yaml"), "--out", str(out)]
            + ["--scheduler", address],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        deadline = time.monotonic() + 600
        while not list((out / "cases").glob("*.json")) and time.monotonic() < deadline:
            time.sleep(0.2)
        os.killpg(workers[0].pid, signal.SIGKILL)  # mid-campaign: its running case is lost with it
        output, _ = sweep.communicate(timeout=600)
        assert sweep.returncode == 0, output
        table = load_campaign(out)
        assert len(table) == 6 and set(table["verdict"]) == {"not reached"}  # 1 s: not there yet
        assert json.loads((out / "campaign.json").read_text())["sessions"][0]["workers"] == 2
        assert "cases finished        6 of 6" in output
    finally:
        for p in [*workers, scheduler]:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
