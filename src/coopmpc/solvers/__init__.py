"""Solver back-ends behind one small interface.

A back-end is built once from an :class:`~coopmpc.ocp.OptimalControlProblem` and
then called at every sample with the measured state and a warm start; it returns
a :class:`Solution` and never raises on a failed solve (``success`` is False and
``status`` says why). Register new back-ends in :data:`BACKENDS`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from coopmpc.ocp import OptimalControlProblem


@dataclass
class Solution:
    """The outcome of one solve."""

    w: np.ndarray
    lam_g: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time: float
    objective: float


class Backend(Protocol):
    """What the controller needs of a solver."""

    name: str
    options: dict[str, Any]

    def solve(self, x0: np.ndarray, w_guess: np.ndarray, lam_guess: np.ndarray | None) -> Solution:
        """Solve the OCP from the measured state x0 with a warm start."""
        ...


BACKENDS: dict[str, Callable[..., Backend]] = {}


def compile_by_default() -> bool:
    """Whether back-ends compile their functions to C unless told: ``COOPMPC_COMPILE=0`` turns it off."""
    return os.environ.get("COOPMPC_COMPILE", "1").lower() not in ("0", "false", "no", "off")


def register(name: str) -> Callable:
    """Class decorator adding a back-end to :data:`BACKENDS`."""

    def wrap(cls):
        BACKENDS[name] = cls
        return cls

    return wrap


def make_backend(
    name: str,
    ocp: OptimalControlProblem,
    options: dict[str, Any] | None = None,
    time_limit: float | None = None,
) -> Backend:
    """Build the named back-end for an OCP."""
    if name not in BACKENDS:
        raise ValueError(f"unknown solver '{name}'; available: {sorted(BACKENDS)}")
    return BACKENDS[name](ocp, options or {}, time_limit)


from coopmpc.solvers import nlp as _nlp  # noqa: E402,F401  (registers ipopt and fatrop)
from coopmpc.solvers import sqp as _sqp  # noqa: E402,F401  (registers sqp and rti)
