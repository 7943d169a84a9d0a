"""The benchmark's generated teams are valid scenarios; the table prints every column."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import Case

from coopmpc.bench import COLUMNS, format_table, team_scenario


@pytest.mark.parametrize("n", [2, 5, 8])
def test_generated_teams_are_valid_and_holdable(n):
    sc = Case(team_scenario(n))  # building validates grasps, clearances, bounds
    assert len(sc.agents) == n and sc.system.nx == 8 + 4 * n
    u = sc.system.holding_wrench(sc.x0)
    assert np.abs(u).max() <= 5.0  # at most half the input bound, as the paper scenarios
    r = np.array(sc.system.grasp_residual(sc.x_des))
    assert np.abs(r).max() < 1e-9


def test_horizon_variant():
    assert team_scenario(3, 20).controller.intervals == 20


def test_team_needs_two_agents():
    with pytest.raises(ValueError, match="at least 2"):
        team_scenario(1)


def test_table_has_every_column():
    row = {c: 1.0 for c, _ in COLUMNS} | {
        "scenario": "s",
        "solver": "ipopt",
        "ok": "yes",
        "speed-up": "1.0x",
        "fallbacks": 0,
    }
    text = format_table([row])
    assert all(c in text.splitlines()[0] for c, _ in COLUMNS)


def test_solver_option_variants_give_a_row_each_for_the_back_ends_that_have_the_option():
    from coopmpc.bench import run_benchmark

    options = {"qp": ["daqp", "hpipm"], "sensitivities": ["frozen"]}
    rows = run_benchmark(["paper-1"], ["ipopt", "sqp", "rti"], duration=0.3, options=options)
    assert [(r["solver"], r["qp"], r["sensitivities"]) for r in rows] == [
        ("ipopt", "-", "-"),
        ("sqp", "daqp", "-"),
        ("sqp", "hpipm", "-"),
        ("rti", "daqp", "frozen"),
        ("rti", "hpipm", "frozen"),
    ]
    assert all(r["fallbacks"] == 0 and r["violations"] == 0 for r in rows)
    assert all(r["speed-up"].endswith("x") for r in rows)  # each against the one ipopt row


def test_switch_variants_give_a_row_each_compared_with_their_own_ipopt():
    from coopmpc.bench import run_benchmark

    switches = {"midpoints": [False, True], "check stop": [True]}
    rows = run_benchmark(["paper-1"], ["ipopt", "rti"], duration=0.3, switches=switches)
    assert all(r["check stop"] == "on" for r in rows)
    assert [(r["midpoints"], r["solver"]) for r in rows] == [
        ("off", "ipopt"),
        ("off", "rti"),
        ("on", "ipopt"),
        ("on", "rti"),
    ]
    assert all(r["fallbacks"] == 0 and r["violations"] == 0 for r in rows)
    assert rows[2]["speed-up"] == "1.0x" and rows[0]["speed-up"] == "1.0x"


def test_an_unknown_switch_is_named():
    from coopmpc.bench import run_benchmark

    with pytest.raises(ValueError, match="no switch.*choose from"):
        run_benchmark(["paper-1"], ["rti"], switches={"midpoint": [True]})
    with pytest.raises(ValueError, match="no solver option.*choose from"):
        run_benchmark(["paper-1"], ["rti"], options={"sensitivity": ["frozen"]})
