"""The condensed QP solved by DAQP is the stage-wise QP's solution: its KKT conditions hold,
HPIPM finds the same step, and a step prepared before the measurement equals one made after it."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import case

from coopmpc import build
from coopmpc.solvers import make_backend
from coopmpc.solvers.sqp import DENSE_QP_MAX_INPUTS


@pytest.fixture(scope="module", params=["paper-1", "paper-2"])
def qps(request):
    """An OCP with both QP solvers, and the converged plan from its start."""
    sc = case(request.param)
    ocp = sc.ocp()
    dense = make_backend("sqp", ocp, {"qp": "daqp"})
    stagewise = make_backend("sqp", ocp, {"qp": "hpipm"})
    plan = dense.solve(sc.x0, ocp.initial_guess(sc.x0), None)
    assert plan.success, plan.status
    return sc, ocp, dense.gn, stagewise.gn, plan.w


def perturbed(sc, ocp, w, rng):
    """A linearisation point off the plan and a measurement off its first state."""
    w = w + 1e-2 * rng.standard_normal(len(w))
    x0 = w[ocp.layout.x_index(0)] + 1e-2 * rng.standard_normal(ocp.system.nx)
    return w, x0


def kkt_errors(gn, w, g, A, grad, step):
    """The stage-wise QP's KKT residuals at a step: stationarity (relative to the gradient),
    the equality rows, the inequality rows and bounds, and complementarity with the signs."""
    ocp = gn.ocp
    H = gn.H_cost_dense + gn.regularization * np.eye(len(w))
    A = np.asarray(A.full()) if hasattr(A, "full") else A
    d, lam_g, lam_x = step.d, step.lam_g, step.lam_x
    stationarity = H @ d + grad + A.T @ lam_g + lam_x
    row = g + A @ d
    eq = np.asarray(ocp.equality, bool)
    lo, hi = gn.lbg.copy(), gn.ubg.copy()
    x0 = ocp.layout.x_index(0)
    lam_rows = lam_g.copy()
    # the initial-state rows are x_0's bounds: their multipliers sit on lam_x[x_0]
    bx_lo, bx_hi = ocp.lbw - w, ocp.ubw - w
    bx_lo[x0] = bx_hi[x0] = -g[gn.x0_rows]
    lam_bounds = lam_x.copy()
    lam_bounds[x0] = 0.0  # an equality: any sign
    lam_rows[eq] = 0.0
    with np.errstate(invalid="ignore"):
        comp = np.concatenate(
            [
                np.where(
                    lam_rows > 0, lam_rows * (hi - row), np.where(lam_rows < 0, -lam_rows * (row - lo), 0)
                ),
                np.where(
                    lam_bounds > 0,
                    lam_bounds * (bx_hi - d),
                    np.where(lam_bounds < 0, -lam_bounds * (d - bx_lo), 0),
                ),
            ]
        )
    scale = max(1.0, np.max(np.abs(grad)))
    return {
        "stationarity": np.max(np.abs(stationarity)) / scale,
        "equality": np.max(np.abs(row[eq])),
        "inequality": max(
            np.max(np.maximum(lo - row, row - hi)[~eq]), np.max(np.maximum(bx_lo - d, d - bx_hi))
        ),
        "complementarity": np.max(np.abs(comp)) / scale,
    }


def test_the_dense_step_is_the_stagewise_qps_kkt_point(qps):
    sc, ocp, dense, stagewise, plan = qps
    rng = np.random.default_rng(3)
    for _ in range(6):
        w, x0 = perturbed(sc, ocp, plan, rng)
        p = ocp.parameters(x0)
        g, A, grad = dense.linearise(w, p)
        step = dense.step(w, g, A, grad)
        assert step.ok, step.status
        errors = kkt_errors(dense, w, g, A, grad, step)
        assert errors["stationarity"] < 1e-8 and errors["complementarity"] < 1e-8, errors
        assert errors["equality"] < 1e-10 and errors["inequality"] < 1e-9, errors
        # HPIPM's interior point on the stage-wise QP reaches the same step, to its tolerance
        g_h, A_h, grad_h = stagewise.linearise(w, p)
        reference = stagewise.step(w, g_h, A_h, grad_h)
        assert reference.ok
        np.testing.assert_allclose(g_h, g, rtol=0, atol=1e-12)
        assert np.max(np.abs(step.d - reference.d)) <= 1e-3 * max(1.0, np.max(np.abs(reference.d)))
        hpipm_errors = kkt_errors(stagewise, w, g_h, A_h, grad_h, reference)
        assert errors["stationarity"] <= max(hpipm_errors["stationarity"], 1e-9)


def test_a_step_prepared_before_the_measurement_is_the_step_made_after_it(qps):
    """rti condenses in its preparation; the feedback's step for any measurement must be the
    one condensed and solved with that measurement from scratch."""
    sc, ocp, dense, _, plan = qps
    rng = np.random.default_rng(5)
    w, _ = perturbed(sc, ocp, plan, rng)
    g, A, grad = dense.linearise(w, ocp.parameters(w[ocp.layout.x_index(0)]))
    dense.prepare_step(w, g, A, grad)
    for _ in range(3):
        x0 = w[ocp.layout.x_index(0)] + 1e-2 * rng.standard_normal(ocp.system.nx)
        g_now = g.copy()
        g_now[dense.x0_rows] = w[ocp.layout.x_index(0)] - x0
        prepared = dense.step(w, g_now, A, grad)
        g_fresh, A_fresh, grad_fresh = dense.linearise(w, ocp.parameters(x0))  # new arrays: condensed anew
        fresh = dense.step(w, g_fresh, A_fresh, grad_fresh)
        np.testing.assert_allclose(prepared.d, fresh.d, rtol=0, atol=1e-9)
        np.testing.assert_allclose(prepared.lam_g, fresh.lam_g, rtol=1e-7, atol=1e-6)


def test_the_stage_blocked_products_are_the_full_ones(qps):
    """Condensing multiplies each group of inequality rows on its span of columns only, and
    the Hessian as its diagonal and coupled block: the same matrices as the full products."""
    sc, ocp, dense, _, plan = qps
    w, _ = perturbed(sc, ocp, plan, np.random.default_rng(7))
    g, A, grad = dense.linearise(w, ocp.parameters(w[ocp.layout.x_index(0)]))
    q = dense.dense
    assert q.condense(w, g, A, grad, dense.H_cost_dense, dense.regularization)
    assert len(q.blocks) == ocp.N  # one group per stage
    covered = np.zeros(A.shape, bool)
    for _, rows, span in q.blocks:
        covered[rows, span] = True
    rows = q.ineq_rows
    assert not np.any(A[rows][~covered[rows]] != 0.0)  # no row reaches outside its group's columns
    A_I = A[q.ineq_rows]
    H = dense.H_cost_dense + dense.regularization * np.eye(len(w))
    np.testing.assert_allclose(q.G, A_I @ q.Z, rtol=1e-12, atol=1e-12 * np.abs(A).max())
    np.testing.assert_allclose(q.Oe, A_I @ q.Ze, rtol=1e-12, atol=1e-12 * np.abs(A).max())
    np.testing.assert_allclose(q.Hd, q.Z.T @ H @ q.Z, rtol=1e-10, atol=1e-10 * np.abs(q.Hd).max())


def test_a_step_without_multipliers_is_the_same_step(qps):
    """rti's feedback asks for no multipliers: the same step, none formed."""
    sc, ocp, dense, _, plan = qps
    w, x0 = perturbed(sc, ocp, plan, np.random.default_rng(8))
    g, A, grad = dense.linearise(w, ocp.parameters(x0))
    full, bare = dense.step(w, g, A, grad), dense.step(w, g, A, grad, multipliers=False)
    assert full.ok and bare.ok and full.lam_g is not None
    np.testing.assert_array_equal(bare.d, full.d)
    assert bare.lam_g is None and bare.lam_x is None


def test_an_infeasible_or_broken_dense_qp_fails_with_its_reason(qps):
    sc, ocp, dense, _, plan = qps
    p = ocp.parameters(plan[ocp.layout.x_index(0)])
    g, A, grad = dense.linearise(plan, p)
    A_nan = A.copy()
    A_nan[0, 0] = np.nan
    step = dense.step(plan, g, A_nan, grad)
    assert not step.ok and step.status == "non-finite linearisation"
    # a state row whose bounds cross: no step can meet it
    row = int(np.flatnonzero(~np.asarray(ocp.equality, bool))[0])
    lbg = dense.lbg
    try:
        dense.lbg = lbg.copy()
        dense.lbg[row] = dense.ubg[row] + 1.0
        step = dense.step(plan, g, A, grad)
    finally:
        dense.lbg = lbg
    assert not step.ok and step.status == "infeasible"


def test_auto_condenses_short_horizons_only():
    short = case("paper-1")
    assert make_backend("rti", short.ocp()).gn.qp_solver == "daqp"
    nu = short.system.nu
    horizon = (DENSE_QP_MAX_INPUTS // nu + 1) * short.controller.h
    long = build(short.scenario.with_changes({"controller.horizon": horizon}))
    ocp = long.ocp()
    assert ocp.N * nu > DENSE_QP_MAX_INPUTS
    assert make_backend("rti", ocp).gn.qp_solver == "hpipm"


def test_a_condensed_hessian_daqp_cannot_factorise_fails_the_step_not_the_run(qps, monkeypatch):
    """On a random paper-2 scene a linearisation near a singularity (Jacobian entries of 1e12)
    gave a condensed Hessian DAQP's set-up refused (exit flag -1): that step fails with the
    reason, and the next linearisation gets a fresh workspace."""
    sc, ocp, dense, _, plan = qps
    p = ocp.parameters(plan[ocp.layout.x_index(0)])
    g, A, grad = dense.linearise(plan, p)
    model = dense.dense.model

    class Refusing:  # DAQP's set-up refusing the condensed Hessian
        def update(self, **kwargs):
            return -1

    monkeypatch.setattr(dense.dense, "model", Refusing())
    step = dense.step(plan, g, A, grad)
    assert not step.ok and "ill-conditioned" in step.status
    assert dense.dense.model is None
    g, A, grad = dense.linearise(plan, p)  # a new linearisation: set up anew
    step = dense.step(plan, g, A, grad)
    assert step.ok and dense.dense.model is not model


@pytest.mark.parametrize("change", ["reference", "margin"])
def test_a_change_between_preparation_and_feedback_is_in_the_step(qps, change):
    """rti's feedback takes what changed after its preparation: a new reference to track (a
    guide's, set at the measurement) and tighter bounds (the error margin's) give the step a
    preparation made after the change gives."""
    sc, ocp, _, _, plan = qps
    rng = np.random.default_rng(11)
    w, x0 = perturbed(sc, ocp, plan, rng)
    steps = []
    for prepared_first in (True, False):
        rti = make_backend("rti", ocp, {"qp": "daqp"})
        rti.initialised = True  # a warm loop: one step per sample
        try:
            if prepared_first:
                rti.prepare(w)
            if change == "reference":
                X = np.tile(ocp.x_des, (ocp.N + 1, 1))
                X[:, 0] += 0.3  # the reference 0.3 m to the side
                ocp.set_reference(X)
            else:
                ocp.set_parameters(state_margin=np.full(len(ocp.current_state_set.lower), 2e-2))
            if not prepared_first:
                rti.prepare(w)
            steps.append(rti.feedback(x0).w)
        finally:  # the module's OCP as it was
            ocp.set_reference(None)
            ocp.set_parameters(state_margin=None)
    assert np.abs(steps[0] - w).max() > 1e-6
    np.testing.assert_allclose(steps[0], steps[1], rtol=0, atol=1e-9)
