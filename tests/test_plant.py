"""A plant that is not the model: the scenario's ``plant`` section (object, noise, delay, push).

By default the plant is the model (every earlier result unchanged); each difference acts on
the plant only: the controller's model keeps the scenario's object, it sees the noisy
measurement, its decision reaches the plant ``input_delay`` samples later, and a wrench
pushes the object from ``disturbance.start`` on.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from helpers import case

import coopmpc


@pytest.fixture(scope="module")
def nominal():
    return coopmpc.simulate(case("paper-2").problem, solver="rti", duration=0.5)


def run(changes: dict, duration: float = 0.5):
    scenario = coopmpc.load_scenario("paper-2").with_changes({f"plant.{k}": v for k, v in changes.items()})
    return coopmpc.build(scenario), coopmpc.simulate(coopmpc.build(scenario), solver="rti", duration=duration)


def test_by_default_the_plant_is_the_model(nominal):
    np.testing.assert_array_equal(nominal.u_applied, nominal.u)
    np.testing.assert_array_equal(nominal.x_measured, nominal.x[:-1:10])
    np.testing.assert_array_equal(nominal.disturbance, 0.0)
    assert coopmpc.build(coopmpc.load_scenario("paper-2")).plant.theta is None


def test_a_heavier_object_changes_the_plant_not_the_model(nominal):
    problem, result = run({"object.mass": 0.78})  # paper-2's plate is 0.6 kg: +30 %
    assert problem.plant.theta[0] == pytest.approx(0.78)
    assert problem.situation.theta[0] == pytest.approx(0.6)  # the controller's model
    np.testing.assert_array_equal(result.u[0], nominal.u[0])  # the same first decision ...
    assert np.abs(result.x[10] - nominal.x[10]).max() > 1e-6  # ... moves the heavier object otherwise
    assert np.abs(result.x[-1] - nominal.x[-1]).max() > 1e-4


def test_measurement_noise_is_seeded_and_of_its_size(nominal):
    _, a = run({"measurement_noise": {"pose": 1e-3, "velocity": 1e-3, "joints": 1e-3, "seed": 7}})
    _, b = run({"measurement_noise": {"pose": 1e-3, "velocity": 1e-3, "joints": 1e-3, "seed": 7}})
    _, c = run({"measurement_noise": {"pose": 1e-3, "velocity": 1e-3, "joints": 1e-3, "seed": 8}})
    np.testing.assert_array_equal(a.x, b.x)
    assert np.abs(a.x - c.x).max() > 0
    error = a.x_measured - a.x[:-1:10]
    assert 0.7e-3 < error.std() < 1.3e-3  # 5 samples x 20 entries


def test_an_input_delay_applies_each_decision_later():
    problem, result = run({"input_delay": 2})
    np.testing.assert_array_equal(result.u_applied[2:], result.u[:-2])
    hold = problem.system.holding_wrench(problem.x0, problem.situation.theta)
    np.testing.assert_allclose(result.u_applied[:2], np.tile(hold, (2, 1)))


def test_a_disturbance_pushes_from_its_start():
    _, result = run({"disturbance": {"wrench": [0, 0, -1.2, 0, 0, 0], "start": 0.2}})
    np.testing.assert_array_equal(result.disturbance[:2], 0.0)
    np.testing.assert_array_equal(result.disturbance[2:], np.tile([0, 0, -1.2, 0, 0, 0], (3, 1)))


def test_a_wrench_on_the_object_is_the_inputs_that_exert_it():
    """f with an external wrench w on the object equals f with the inputs shifted by the least-norm
    u_w, G^T u_w = w (restricted to the task): the wrench enters where the agents' wrenches do."""
    sy = case("paper-2").system
    x = case("paper-2").x0
    u = sy.holding_wrench(x)
    w = np.array([0.3, -0.2, 0.9, 0.4, 0.0, 0.0])
    theta = sy.theta_nominal.copy()
    theta[10:16] = w
    _, _, _, G, _ = (np.array(v) for v in sy.coupled(x))
    u_w = G @ np.linalg.solve(G.T @ G, sy.S @ w)
    pushed = np.array(sy.f_param(x, u, theta)).ravel()
    shifted = np.array(sy.f_param(x, u + u_w, sy.theta_nominal)).ravel()
    np.testing.assert_allclose(pushed, shifted, atol=1e-12)
    assert np.abs(pushed - np.array(sy.f(x, u)).ravel()).max() > 1e-3
    assert isinstance(sy.f_param(ca.DM(x), ca.DM(u), ca.DM(theta)), ca.DM)


def test_heavier_agents_in_the_plant_only():
    """plant.agents: a base and a link heavier in the plant than in the model. The plant's own
    holding wrench keeps it at rest; the model's lets it move (the model is not changed)."""
    from coopmpc.simulation import Plant

    sc = coopmpc.load_scenario("paper-1").with_changes(
        {"plant.agents": {"agent1": {"base": {"mass": 6.5}, "links": {"a2": {"mass": 0.3}}}}}
    )
    problem = coopmpc.build(sc)
    model, truth = problem.system, problem.plant.system
    assert truth is not None and truth is not model
    x, theta = problem.x0, problem.situation.theta
    m = model.m
    np.testing.assert_allclose(model.holding_wrench(x), case("paper-1").system.holding_wrench(x), atol=1e-12)
    u_true = truth.holding_wrench(x, theta)
    _, xs = Plant(truth).step(x, u_true, 0.0, 0.1)
    assert np.abs(xs[-1][m : 2 * m]).max() < 1e-9
    _, xs = Plant(truth).step(x, model.holding_wrench(x, theta), 0.0, 0.1)
    assert np.abs(xs[-1][m : 2 * m]).max() > 1e-3
