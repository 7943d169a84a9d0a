"""Helpers shared by the test modules: paper constants, consistent states, matrix checks."""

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


def consistent_state(scenario, rng: np.random.Generator, pose_step: float = 0.1, speed: float = 0.3):
    """A state satisfying the grasps: the paper's start pose perturbed, q by inverse kinematics.

    Returns ``(x, residual)``; the object velocity is random with entries up to ``speed``.
    """
    system = scenario.system
    m = system.m
    x0 = scenario.x0()
    x_O = np.asarray(scenario.object_pose0, float) + rng.uniform(-pose_step, pose_step, m)
    q, residual = system.inverse_kinematics(x_O, x0[2 * m :])
    v_O = rng.uniform(-speed, speed, m)
    return system.state(x_O, v_O, q), residual
