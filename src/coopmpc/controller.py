"""The sampled-data NMPC loop of eq. (control_input_star).

At each sampling time t_i: take x(t_i), solve the OCP warm-started from the shifted
previous solution, and apply the first input over [t_i, t_i + h). If the solver
fails, exceeds its time limit, or returns a non-finite input, apply the previous
plan shifted by one interval, the admissible input u-bar of the paper's feasibility
proof (Appendix C): the rest of the last plan, then the terminal controller u_f
(the LQR of the Riccati terminal weight, clipped to U). Each is recorded as a
fallback. The controller never raises on a failed solve and never returns a
non-finite input.

The situation may change while the loop runs: :meth:`Controller.set_goal`,
:meth:`~Controller.set_obstacles` and :meth:`~Controller.set_parameters` take effect
at the next sample, with no rebuild and no compile (they change the OCP's runtime
parameters and bounds); the warm start is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coopmpc.ocp import OptimalControlProblem
from coopmpc.solvers import Backend


@dataclass
class StepInfo:
    """What happened at one sampling time."""

    u: np.ndarray
    status: str
    success: bool
    fallback: bool
    solve_time: float
    iterations: int
    objective: float


class Controller:
    """NMPC controller: a plain object with a ``step(x) -> StepInfo``."""

    def __init__(self, ocp: OptimalControlProblem, backend: Backend) -> None:
        self.ocp = ocp
        self.backend = backend
        self.plan: np.ndarray | None = None  # last admissible w
        self.lam: np.ndarray | None = None
        self.plan_age = 0  # samples since the plan was computed (its input index now)

    def set_goal(self, pose: np.ndarray, q_des: np.ndarray | None = None) -> None:
        """A new goal pose of the object (q_des by inverse kinematics unless given)."""
        self.ocp.set_goal(pose, q_des)

    def set_obstacles(self, **obstacles: np.ndarray) -> None:
        """Where the obstacles are now: ``centers`` (Z, 3), ``velocities`` (Z, 3), ``shapes``
        (Z, 3, 3), any of them (see :meth:`~coopmpc.ocp.OptimalControlProblem.set_obstacles`)."""
        self.ocp.set_obstacles(**obstacles)

    def set_parameters(self, **values: object) -> None:
        """Weights, load, barrier decay or bounds by name (see
        :meth:`~coopmpc.ocp.OptimalControlProblem.set_parameters`)."""
        self.ocp.set_parameters(**values)

    def _fallback_input(self, x: np.ndarray) -> np.ndarray:
        """u-bar: the last plan's input for the current interval, then the terminal controller u_f."""
        if self.plan is None or self.plan_age >= self.ocp.N:
            return self.ocp.terminal_input(x)
        _, U = self.ocp.layout.unpack(self.plan)
        return U[self.plan_age]

    def step(self, x: np.ndarray) -> StepInfo:
        """Compute the input to apply over the next sampling period from the measured state."""
        ocp = self.ocp
        lam = None
        if self.plan is None:
            guess = ocp.initial_guess(x)
        else:
            self.plan_age += 1
            guess = self.plan
            for _ in range(self.plan_age):
                guess = ocp.shifted_guess(guess, x)
            lam = self.lam if self.plan_age == 1 else None
        sol = self.backend.solve(x, guess, lam)
        u = ocp.layout.unpack(sol.w)[1][0]
        if sol.success and np.all(np.isfinite(u)):
            self.plan, self.lam, self.plan_age = sol.w, sol.lam_g, 0
            return StepInfo(u, sol.status, True, False, sol.solve_time, sol.iterations, sol.objective)
        u = self._fallback_input(x)
        return StepInfo(u, sol.status, False, True, sol.solve_time, sol.iterations, sol.objective)
