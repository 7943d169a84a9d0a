"""The controller's fallback when no admissible plan exists: brake to rest, verified on the model.

A failed solve (the solver's own failure, a time limit, a non-finite plan) leaves the
controller without a plan it can trust. It then brakes: the object's velocity is
brought to zero at a rate k while the team keeps holding it,

    G^T u = g~(x) + C~(x) v_O - k M~(x) v_O,   u = G (G^T G)^-1 G^T u   (least-norm load sharing),

so that on the model ``M~ v_O' = -k M~ v_O``: the velocity decays as ``exp(-k t)`` and the
object stops within ``|v_O| / k`` of where it is (eq. coupled_dynamics of the paper with the
closed-chain terms M~, C~, g~ and the grasp matrix G). Inputs are kept in U (clipped to the
box, or the braking part scaled down until the torques hold). Which rate: every candidate
rate is simulated on the model (the OCP's RK4 step, obstacles moving as predicted) until
the team is at rest or for ``horizon`` seconds, and the one that keeps every bound for the
most samples (all of them, if any stop does), then whose nearest state constraint
(:meth:`~coopmpc.constraints.ConstraintSet.margins`) stays furthest inside its bound, is
applied; it never steers toward the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coopmpc.constraints import obstacle_env
from coopmpc.ocp import OptimalControlProblem

RATES = (0.5, 1.0, 2.0, 4.0)  # 1/s


@dataclass(frozen=True)
class Braking:
    """The braking action chosen at one sample: the input, the rate k, and the nearest
    constraint along its predicted stop (name, relative margin; negative: violated). Rate 0:
    no stop stayed inside the bounds, and the failed plan's first input, whose next sample
    did best, is applied (:meth:`Brake.choose`)."""

    u: np.ndarray
    rate: float
    nearest: str
    margin: float


class Brake:
    """Brings the team to rest holding the object (see the module docstring)."""

    def __init__(
        self, ocp: OptimalControlProblem, rates: tuple[float, ...] = RATES, horizon: float = 2.0
    ) -> None:
        self.ocp, self.rates, self.horizon = ocp, rates, horizon

    def law(self, x: np.ndarray, rate: float) -> np.ndarray:
        """The braking input at state x for decay rate ``rate``, in U."""
        ocp, system = self.ocp, self.ocp.system
        m = system.m
        v = x[m : 2 * m]
        M, C, g, G, _ = (np.array(a) for a in system.coupled_param(x, ocp.situation.theta))
        wrench = g.ravel() + C @ v - rate * (M @ v)
        G_pinv_T = G @ np.linalg.inv(G.T @ G)
        u_hold, u = G_pinv_T @ g.ravel(), G_pinv_T @ wrench
        return self.into_input_set(x, u_hold, u)

    def into_input_set(self, x: np.ndarray, u_hold: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u inside U: clipped to the box; for a torque set, u_hold + a (u - u_hold) with the
        largest a in [0, 1] (halving) whose torques hold, then clipped."""
        ocp = self.ocp
        if ocp.torque_set is not None:
            for _ in range(20):
                tau = np.array(ocp.torque_set.function(x, u)).ravel()
                if np.all(tau >= ocp.torque_lower) and np.all(tau <= ocp.torque_upper):
                    break
                u = u_hold + 0.5 * (u - u_hold)
        return np.clip(u, ocp.u_lower, ocp.u_upper)

    def _interval(self, x: np.ndarray, u: np.ndarray, t: float) -> tuple[np.ndarray, float, int]:
        """One sample from x with u on the model: the next state, and the smallest relative
        margin of any state constraint at its substeps and its end, with its row."""
        ocp = self.ocp
        s, cs = ocp.situation, ocp.current_state_set
        h, substeps = ocp.h, ocp.config.rk_substeps
        x_next, x_sub = (np.array(a) for a in ocp.F(x, u, s.theta))
        worst, row = np.inf, 0
        for j, xs in enumerate([*x_sub.T, x_next.ravel()]):
            tau = t + (j + 1) / substeps * h
            env = obstacle_env(s.obstacle_center + tau * s.obstacle_velocity, s.obstacle_shape)
            margins = cs.margins(cs(xs, env))
            k = int(np.nanargmin(margins)) if np.any(np.isfinite(margins)) else 0
            if not margins[k] >= worst:  # also catches NaN
                worst, row = float(margins[k]), k
        return x_next.ravel(), worst, row

    def predict(self, x: np.ndarray, rate: float) -> tuple[float, int, float, int]:
        """The smallest relative margin of any state constraint along the braking predicted
        from x, the row it belongs to (index), the smallest margin over the first sample, and
        the samples the stop keeps every bound for (all of them if it does)."""
        ocp = self.ocp
        worst, row, first = np.inf, 0, np.nan
        steps = max(1, int(round(self.horizon / ocp.h)))
        inside = steps
        for step in range(steps):
            x, margin, k = self._interval(x, self.law(x, rate), step * ocp.h)
            if step == 0:
                first = margin
            if not margin >= worst:
                worst, row = margin, k
            if not margin >= 0 and inside == steps:
                inside = step
            if not np.all(np.isfinite(x)) or np.linalg.norm(x[ocp.system.m : 2 * ocp.system.m]) < 1e-4:
                break
        return worst, row, first, inside

    def choose(self, x: np.ndarray, plan_input: np.ndarray | None = None) -> Braking:
        """The braking action whose predicted stop keeps the nearest constraint furthest inside.

        Only stops whose first sample (the one applied now) keeps every bound are chosen
        from. When no stop's first sample does (a state the law cannot slow inside the
        bounds, for instance an arm whose joint speeds grow as the object slows), the next
        sample matters most: the candidate whose first sample keeps its nearest constraint
        furthest inside is applied, among the braking rates and ``plan_input`` (the first
        input of the plan the failed solve left, if given, finite and in U; ``rate`` 0 in the
        result)."""
        ocp = self.ocp
        names = ocp.current_state_set.names
        options = []
        for rate in self.rates:
            margin, row, first, inside = self.predict(x, rate)
            options.append((margin, first, Braking(self.law(x, rate), rate, names[row], margin), inside))
        admissible = [o for o in options if o[1] >= 0]  # whose next sample keeps every bound
        if admissible:
            # the stop that keeps every bound longest (all the way, if any does), then the one
            # whose nearest constraint stays furthest inside
            return max(admissible, key=lambda o: (o[3], o[0] if np.isfinite(o[0]) else -np.inf))[2]
        if (
            plan_input is not None
            and np.all(np.isfinite(plan_input))
            and np.all(plan_input >= ocp.u_lower)
            and np.all(plan_input <= ocp.u_upper)
        ):
            _, first, row = self._interval(x, plan_input, 0.0)
            options.append((first, first, Braking(np.array(plan_input, float), 0.0, names[row], first), 0))
        return max(options, key=lambda o: o[1] if np.isfinite(o[1]) else -np.inf)[2]
