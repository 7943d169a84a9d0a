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
the team is at rest or for ``horizon`` seconds, and the one whose nearest state constraint
(:meth:`~coopmpc.constraints.ConstraintSet.margins`) stays furthest inside its bound is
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
    constraint along its predicted stop (name, relative margin; negative: violated)."""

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

    def predict(self, x: np.ndarray, rate: float) -> tuple[np.ndarray, float]:
        """The smallest relative margin of any state constraint along the braking predicted
        from x, and the row it belongs to (index)."""
        ocp = self.ocp
        s, cs = ocp.situation, ocp.current_state_set
        theta, h = s.theta, ocp.h
        substeps = ocp.config.rk_substeps
        worst, row = np.inf, 0
        t = 0.0
        for _ in range(max(1, int(round(self.horizon / h)))):
            u = self.law(x, rate)
            x_next, x_sub = (np.array(a) for a in ocp.F(x, u, theta))
            states = [*x_sub.T, x_next.ravel()]
            for j, xs in enumerate(states):
                tau = t + (j + 1) / substeps * h
                env = obstacle_env(s.obstacle_center + tau * s.obstacle_velocity, s.obstacle_shape)
                margins = cs.margins(cs(xs, env))
                k = int(np.nanargmin(margins)) if np.any(np.isfinite(margins)) else 0
                if not margins[k] >= worst:  # also catches NaN
                    worst, row = float(margins[k]), k
            x, t = x_next.ravel(), t + h
            if not np.all(np.isfinite(x)) or np.linalg.norm(x[ocp.system.m : 2 * ocp.system.m]) < 1e-4:
                break
        return worst, row

    def choose(self, x: np.ndarray) -> Braking:
        """The braking action whose predicted stop keeps the nearest constraint furthest inside."""
        best: Braking | None = None
        for rate in self.rates:
            margin, row = self.predict(x, rate)
            if best is None or margin > best.margin:
                name = self.ocp.current_state_set.names[row]
                best = Braking(self.law(x, rate), rate, name, margin)
        assert best is not None
        return best
