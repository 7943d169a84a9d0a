"""The headline results, regressed: the paper's scenarios run to the end with rti.

Each closed loop runs its full duration (80 s and 100 s of simulated time, on CasADi's
virtual machine) and must give the verdict the README reports: converged to 1 cm and
0.01 rad, no constraint violated at any recorded point (between the samples too), no
fallback, the grasp rigid.
"""

from __future__ import annotations

import pytest

import coopmpc
from coopmpc.analysis import compute_metrics


@pytest.mark.parametrize("name", ["paper-1", "paper-2"])
def test_paper_scenario_converges_with_rti_and_violates_nothing(name):
    result = coopmpc.simulate(coopmpc.load_scenario(name), solver="rti")
    m = compute_metrics(result)
    assert m.complete, m.status
    assert m.converged, (m.final_position_error, m.final_angle_error)
    assert m.violation_points == 0, m.violations
    assert m.u_bound_violations == 0
    assert m.fallbacks == 0
    assert m.ok
