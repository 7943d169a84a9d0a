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
    assert m.softened == 0  # the softened OCP is the hard one wherever that is feasible


@pytest.mark.parametrize("factor", [1.3, 0.7])
def test_a_wrong_object_mass_never_leads_to_a_collision_a_violation_or_a_fallback(factor):
    """paper-1 with the plant's object 30 % heavier or lighter than the model, with rti: the
    controller settles off its goal (no integral action) but stays safe: no collision at any
    recorded point, no fallback storm (with hard constraints it fell back at 726 of 800
    samples and collided), nothing violated at any recorded point (the margin learns the
    prediction error; capped at a quarter of a speed bound, the lighter object crossed one by
    10 % at 2 points), the grasp rigid, and the run complete."""
    scenario = coopmpc.load_scenario("paper-1")
    scenario = scenario.with_changes({"plant.object.mass": factor * scenario.object.mass})
    m = compute_metrics(coopmpc.simulate(scenario, solver="rti"))
    assert m.complete, m.status
    assert min(m.min_clearance.values()) > 0, m.min_clearance
    assert m.violation_points == 0, m.violations
    assert m.fallbacks < 0.01 * m.samples, m.first_failure
    assert m.u_bound_violations == 0
    assert m.max_grasp_residual < 1e-6


def test_the_beam_between_two_spheres_violates_nothing():
    """examples/beam-between-spheres.yaml, the scene that made the hard-constrained controller
    collapse (infeasible solves, violated joint and speed bounds, an arm in its singularity, a
    stalled plant): with rti, nothing is violated at any recorded point and nothing collides."""
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "examples" / "beam-between-spheres.yaml"
    m = compute_metrics(coopmpc.simulate(coopmpc.load_scenario(path), solver="rti"))
    assert m.complete, m.status
    assert m.violation_points == 0, m.violations
    assert min(m.min_clearance.values()) > 0
    assert m.fallbacks == 0, m.first_failure
