"""The load estimator: its model's derivatives, that it finds a load it was not told, that its
uncertainty is honest, and that with it the closed loop arrives where the model alone stops short."""

from __future__ import annotations

import numpy as np
import pytest

import coopmpc
from coopmpc.analysis import compute_metrics
from coopmpc.analysis.plots import plot_result
from coopmpc.estimation import EstimatorSettings, LoadEstimator
from coopmpc.object import OBJECT_PARAMETERS
from coopmpc.scenario import ScenarioError


@pytest.fixture(scope="module")
def paper1():
    return coopmpc.build(coopmpc.load_scenario("paper-1"))


def _truth(problem, mass_factor=1.3, fx=0.1):
    theta = problem.situation.theta.copy()
    theta[0] *= mass_factor
    theta[OBJECT_PARAMETERS.index("wrench_fx")] = fx
    return theta


def test_the_wrench_is_estimated_only_in_the_task_directions(paper1):
    est = LoadEstimator(paper1.ocp())
    task = paper1.system.task
    assert est.names[0] == "mass"
    wrench = [n for n in est.names if n.startswith("wrench")]
    assert len(wrench) == len(task)  # paper-1's task: one wrench entry per task coordinate
    with pytest.raises(ValueError, match="choose from"):
        LoadEstimator(paper1.ocp(), EstimatorSettings(parameters=("mass", "inertia")))


def test_prediction_jacobian_against_finite_differences(paper1, rng):
    ocp = paper1.ocp()
    est = LoadEstimator(ocp, EstimatorSettings(parameters=("mass", "com", "wrench")))
    m, nx = paper1.system.m, paper1.system.nx
    x = paper1.x0 + 1e-2 * np.r_[np.zeros(m), rng.standard_normal(nx - m)]  # moving, joints moved
    u = ocp.u_hold + rng.standard_normal(paper1.system.nu)
    theta = _truth(paper1)
    _, H = est._predict(x, u, theta)
    H = np.asarray(H)
    assert H.shape == (nx, nx + len(est.index))

    def central(shift_x, shift_theta):
        hi = np.asarray(ocp.F(x + shift_x, u, theta + shift_theta)[0]).ravel()
        lo = np.asarray(ocp.F(x - shift_x, u, theta - shift_theta)[0]).ravel()
        return hi - lo

    for i in range(nx):  # the state's columns
        step = np.zeros(nx)
        step[i] = 1e-6
        fd = central(step, np.zeros(len(theta))) / 2e-6
        assert np.allclose(H[:, i], fd, rtol=1e-5, atol=1e-7), paper1.system.state_names[i]
    for col, k in enumerate(est.index):  # the estimated parameters'
        step = np.zeros(len(theta))
        step[k] = 1e-6 * max(1.0, abs(theta[k]))
        fd = central(np.zeros(nx), step) / (2 * step[k])
        assert np.allclose(H[:, nx + col], fd, rtol=1e-5, atol=1e-8), OBJECT_PARAMETERS[k]


def _holding_near_start(problem, theta, x):
    """The input that makes the object's pose a critically damped oscillator about the start's
    (computed torque on the closed chain with the true load: M (-2 v - e) = G^T u - g - C v)."""
    system = problem.system
    m = system.m
    M, C, g, G, _ = (np.array(a) for a in system.coupled_param(x, theta))
    v, e = x[m : 2 * m], x[:m] - problem.x0[:m]
    wrench = g.ravel() + C @ v - M @ (2.0 * v + e)
    return G @ np.linalg.solve(G.T @ G, wrench)


def _excite(problem, theta_true, samples, noise, seed, walk=True):
    """Measurements of the model driven by random inputs about a law that holds the object
    near its start (so that the random motion stays inside the model's bounds, far from a
    singularity: free random inputs drove the chain into one), and the filter's estimates
    along them (``walk`` False: parameters known to be constant)."""
    ocp = problem.ocp()
    still = {} if walk else {"mass_walk": 0.0, "wrench_walk": 0.0}
    est = LoadEstimator(ocp, EstimatorSettings(measurement_noise=max(noise, 1e-6), **still))
    gen = np.random.default_rng(seed)
    x = problem.x0.copy()
    for _ in range(samples):
        y = x + noise * gen.standard_normal(len(x))
        est.observe(y)
        u = _holding_near_start(problem, theta_true, x) + 0.5 * gen.standard_normal(problem.system.nu)
        est.applied(y, u)
        x = np.asarray(ocp.F(x, u, theta_true)[0]).ravel()
    est.observe(x + noise * gen.standard_normal(len(x)))
    return est


def test_the_filter_finds_a_load_it_was_not_told(paper1):
    """Exact measurements, constant parameters: the filter is a recursive nonlinear least
    squares (iterated) and finds the truth. (With the random walks it trades a little mass for a
    vertical force, which only accelerations tell apart.)"""
    theta = _truth(paper1)
    est = _excite(paper1, theta, 30, 0.0, 1, walk=False)
    truth = theta[est.index]
    assert abs(est.estimate[0] - truth[0]) / truth[0] < 1e-3
    assert np.allclose(est.estimate, truth, atol=1e-4)


def test_with_noise_the_errors_are_within_the_filters_own_uncertainty(paper1):
    """Seeded runs with measurement noise 1e-3: the mass within 5 %, and every error within
    three of the filter's standard deviations in nearly every run (a filter that claims
    more certainty than it has fails this)."""
    theta = _truth(paper1)
    inside, runs = 0, 10
    for seed in range(runs):
        est = _excite(paper1, theta, 60, 1e-3, seed)
        truth = theta[est.index]
        assert abs(est.estimate[0] - truth[0]) / truth[0] < 0.05, seed
        inside += bool(np.all(np.abs(est.estimate - truth) <= 3 * est.std))
    assert inside >= runs - 1


def test_the_estimator_needs_runtime_parameters():
    sc = coopmpc.load_scenario("paper-1")
    with pytest.raises(ScenarioError, match="estimator.*parametric: true"):
        sc.with_changes({"controller.estimator": {}, "controller.parametric": False})
    with pytest.raises(ScenarioError, match="controller.estimator.parameters"):
        sc.with_changes({"controller.estimator": {"parameters": ["mass", "volume"]}})


def test_with_the_estimator_a_heavier_object_arrives(tmp_path):
    """paper-1, the plant's object 30 % heavier and its centre of mass 5 cm off: without the
    estimator the team settles centimetres short (no integral action); with it, within
    1 cm and 0.01 rad with nothing violated, and the mass known to 5 % half way."""
    sc = coopmpc.load_scenario("paper-1")
    sc = sc.with_changes(
        {
            "plant.object.mass": 1.3 * sc.object.mass,
            "plant.object.com": [0.0, 0.0, 0.05],  # along the bar
            "controller.estimator": {},
        }
    )
    result = coopmpc.simulate(sc, solver="rti", out_dir=tmp_path)
    m = compute_metrics(result)
    assert m.converged and m.violation_points == 0 and m.u_bound_violations == 0
    assert m.mass_estimate_error_half_way < 0.05
    loaded = coopmpc.load_result(tmp_path)
    assert loaded.estimate.shape == (len(loaded.t_sample), len(loaded.meta["estimated_parameters"]))
    assert np.all(loaded.estimate_std > 0)
    paths = plot_result(loaded, tmp_path)
    assert any(p.name == "estimates.png" for p in paths)
