"""Helpers shared by the test modules: paper constants, consistent states, matrix checks,
calls counted through CasADi functions."""

from __future__ import annotations

import casadi as ca
import numpy as np

# The paper's printed numbers (section "Simulation Results") and the reconstructed
# geometry of the shared notes (l1 = l2 = 1 m, shoulder height 0.2 m).
PI = np.pi
L1 = L2 = 1.0
SHOULDER = 0.2


def time_derivative(expr: ca.SX, wrt: ca.SX, rate: ca.SX) -> ca.SX:
    """d/dt of a matrix expression of ``wrt`` along ``wrt_dot = rate`` (casadi jtimes)."""
    return ca.reshape(ca.jtimes(ca.vec(expr), wrt, rate), expr.shape[0], expr.shape[1])


def assert_skew(A: np.ndarray, tol: float, what: str) -> None:
    """A + A^T = 0 to tol (relative to the size of A, at least absolute tol)."""
    scale = max(1.0, float(np.abs(A).max()))
    err = float(np.abs(A + A.T).max())
    assert err <= tol * scale, f"{what} is not skew-symmetric: max |A + A^T| = {err:.3g} (|A| ~ {scale:.3g})"


def assert_spd(A: np.ndarray, what: str) -> None:
    """Symmetric (to round-off) with a positive smallest eigenvalue."""
    scale = max(1.0, float(np.abs(A).max()))
    assert np.abs(A - A.T).max() <= 1e-12 * scale, f"{what} is not symmetric"
    lo = float(np.linalg.eigvalsh(0.5 * (A + A.T))[0])
    assert lo > 0, f"{what} is not positive definite (smallest eigenvalue {lo:.3g})"


def assert_f_jacobian_matches_finite_differences(
    system, x: np.ndarray, u: np.ndarray, theta: np.ndarray
) -> None:
    """The Jacobian that CasADi's derivatives of a call to f go through (``f_param.jacobian()``,
    the implicit-function form of :func:`coopmpc.system.dynamics_jacobian`), and
    ``System.jacobians``, against central differences of f in x, u and theta."""
    xdot = np.array(system.f_param(x, u, theta)).ravel()
    blocks = [np.array(b) for b in system.f_param.jacobian()(x, u, theta, xdot)]
    A, B = (np.array(v) for v in system.jacobians(x, u, theta))
    np.testing.assert_allclose(A, blocks[0], rtol=1e-12, atol=1e-12 * np.abs(A).max())
    np.testing.assert_allclose(B, blocks[1], rtol=1e-12, atol=1e-12 * np.abs(B).max())
    h = 1e-6
    points = [x, u, theta]
    for which, jac in enumerate(blocks):
        columns = []
        for k in range(len(points[which])):
            step = np.zeros(len(points[which]))
            step[k] = h * max(1.0, abs(points[which][k]))
            plus, minus = list(points), list(points)
            plus[which], minus[which] = points[which] + step, points[which] - step
            diff = np.array(system.f_param(*plus)).ravel() - np.array(system.f_param(*minus)).ravel()
            columns.append(diff / (2 * step[k]))
        fd = np.column_stack(columns)
        scale = max(1.0, np.abs(fd).max())
        np.testing.assert_allclose(jac, fd, atol=1e-6 * scale, err_msg=f"df/d{('x', 'u', 'theta')[which]}")


def consistent_state(scenario, rng: np.random.Generator, pose_step: float = 0.1, speed: float = 0.3):
    """A state satisfying the grasps: the paper's start pose perturbed, q by inverse kinematics.

    Returns ``(x, residual)``; the object velocity is random with entries up to ``speed``.
    """
    system = scenario.system
    m = system.m
    x0 = scenario.x0
    x_O = np.asarray(scenario.object_pose0, float) + rng.uniform(-pose_step, pose_step, m)
    q, residual = system.inverse_kinematics(x_O, x0[2 * m :])
    v_O = rng.uniform(-speed, speed, m)
    return system.state(x_O, v_O, q), residual


class Case:
    """A scenario (its data) together with the problem built from it, as the tests use both.

    ``case.system``, ``case.x0``, ``case.x_des``, ``case.state_set`` and ``case.ocp()`` come from
    the built :class:`coopmpc.Problem`; every other attribute is the scenario's field.
    """

    def __init__(self, scenario) -> None:
        from coopmpc import build

        self.scenario = scenario
        self.problem = build(scenario)
        self.system = self.problem.system
        self.x0 = self.problem.x0
        self.x_des = self.problem.x_des
        self.state_set = self.problem.state_set

    def ocp(self):
        return self.problem.ocp()

    def __getattr__(self, name: str):
        return getattr(self.__dict__["scenario"], name)


def case(name: str) -> Case:
    """A built-in scenario, loaded and built."""
    from coopmpc import load_scenario

    return Case(load_scenario(name))


def missing(what: str) -> None:
    """A test dependency is missing: skip here, but fail in CI (``CI`` set), where the
    test extras are installed and a skip would hide that a check never ran."""
    import os

    import pytest

    if os.environ.get("CI", "").lower() not in ("", "0", "false"):
        pytest.fail(f"{what} (CI installs the test extras: pip install -e '.[test]')")
    pytest.skip(what)


def assert_drawn_and_reported(result, folder) -> None:
    """A run's link drawing ends at each end-effector at every recorded point; its animation
    (GIF: it needs no ffmpeg) has the frames chosen; its report holds the animation."""
    from PIL import Image

    from coopmpc.analysis.animation import animate, frame_indices
    from coopmpc.analysis.report import run_report

    counts = result.meta["link_counts"]
    ends = np.cumsum(counts) - 1
    assert np.allclose(result.link_points[:, ends], result.ee_pose[:, :, :3], atol=1e-9)
    gif = animate(result, folder / "animation.gif", fps=4, seconds=1.0)
    with Image.open(gif) as image:
        assert image.n_frames == len(frame_indices(result.t, 4, 1.0))
    page = run_report(folder, animation="gif").read_text()
    assert 'id="animation"' in page and "data:image/gif;base64," in page and result.meta["name"] in page


def calls_of(fn) -> dict[str, int]:
    """How often each function is called in one evaluation of the MX function fn, through its calls."""
    counts: dict[str, int] = {}
    if fn.is_a("SXFunction"):
        return counts
    for k in range(fn.n_instructions()):
        node = fn.instruction_MX(k)
        if node.is_call():
            called = node.which_function()
            counts[called.name()] = counts.get(called.name(), 0) + 1
            for name, n in calls_of(called).items():
                counts[name] = counts.get(name, 0) + n
    return counts
