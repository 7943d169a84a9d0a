"""State and input constraints of Problem 1 as CasADi expressions (sets X, E and U).

One :class:`ConstraintSet` serves the optimal control problem (at every shooting
node), the scenario validation (initial and desired states) and the audit of a
result (at every recorded point).

Collision avoidance between ellipsoids ``E(c_a, Q_a)`` and ``E(c_b, Q_b)``
(``Q = P^-1``) has two formulations (``controller.collision``), both rows
``h = F - 1 >= 0`` with a Perram-Wertheim contact function F
(:func:`geometry.contact_function`):

- ``exact`` (default): ``F*``, the contact function at its maximiser over lambda,
  solved inside the expression (:func:`geometry.contact_function_maximum`).
  ``h >= 0`` if and only if the ellipsoids do not overlap; ``h = mu^2 - 1`` where mu
  is the factor by which both must grow about their centres to touch.
- ``conservative``: F at the fixed ``lambda = p / (1 + p)``, ``p = sqrt(tr Q_a / tr Q_b)``
  (rotation invariant, so constant), which is the classical outer bound of the
  Minkowski sum ``E_a + (-E_b)`` by ``Q_ab = (1 + 1/p) Q_a + (1 + p) Q_b``:
  ``h = d^T Q_ab^-1 d - 1``, exact for spheres and aligned ellipsoids of the same
  shape, conservative otherwise, and cheaper.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import casadi as ca
import numpy as np

from coopmpc.geometry import contact_function_maximum
from coopmpc.system import CALL_DERIVATIVES

if TYPE_CHECKING:
    from coopmpc.scenario import Scenario
    from coopmpc.system import System


COLLISION_KINDS = ("agent-obstacle", "object-obstacle", "agent-agent")
CollisionMethod = Literal["exact", "conservative"]


def minkowski_outer_shape(Q_a: ca.SX, Q_b: ca.SX, ratio: float) -> ca.SX:
    """Q of an ellipsoid containing E(0, Q_a) + E(0, Q_b); ratio = p > 0."""
    return (1 + 1 / ratio) * Q_a + (1 + ratio) * Q_b


def ellipsoid_separation(
    c_a: ca.SX, Q_a: ca.SX, c_b: ca.SX, Q_b: ca.SX, ratio: float, method: CollisionMethod = "exact"
) -> ca.SX:
    """h with h >= 0 iff (exact) or only if (conservative) the ellipsoids are disjoint (module doc)."""
    d = c_a - c_b
    if method == "exact":
        return contact_function_maximum(d, Q_a, Q_b)[0] - 1
    return ca.dot(d, ca.solve(minkowski_outer_shape(Q_a, Q_b, ratio), d)) - 1


def trace_ratio(Q_a: np.ndarray, Q_b: np.ndarray) -> float:
    """p = sqrt(tr Q_a / tr Q_b), the trace-minimising choice of the outer bound."""
    return float(np.sqrt(np.trace(Q_a) / np.trace(Q_b)))


@dataclass(frozen=True)
class ConstraintSet:
    """g(x) with lower <= g <= upper; one name and kind per entry."""

    function: ca.Function
    lower: np.ndarray
    upper: np.ndarray
    names: list[str]
    kinds: list[str]

    def tightened(self, backoff: float) -> tuple[np.ndarray, np.ndarray]:
        """Bounds moved inwards by ``backoff * |bound|`` (by ``backoff`` for a zero bound, such
        as a clearance): a margin for the mismatch between the prediction and the plant
        and for the motion between the points where the OCP checks them."""
        lo, hi = self.lower.copy(), self.upper.copy()
        fin_lo, fin_hi = np.isfinite(lo), np.isfinite(hi)
        lo[fin_lo] += backoff * np.where(lo[fin_lo] == 0, 1.0, np.abs(lo[fin_lo]))
        hi[fin_hi] -= backoff * np.where(hi[fin_hi] == 0, 1.0, np.abs(hi[fin_hi]))
        return lo, hi

    def violations(self, g: np.ndarray, tol: float = 0.0) -> list[tuple[str, float, float, float]]:
        """(name, value, lower, upper) of every entry outside its bounds by more than tol."""
        g = np.ravel(g)
        bad = np.nonzero((g < self.lower - tol) | (g > self.upper + tol))[0]
        return [(self.names[k], float(g[k]), float(self.lower[k]), float(self.upper[k])) for k in bad]


def collision_pairs(scenario: Scenario) -> list[tuple[str, int, int | None, int | None]]:
    """(kind, body a, body b, obstacle) for every constrained pair of Problem 1, items 1-3.

    Bodies are indexed as in :meth:`System.body_names` (agents, then the object).
    """
    n = len(scenario.agents)
    pairs = []
    for z in range(len(scenario.obstacles)):
        pairs += [("agent-obstacle", i, None, z) for i in range(n)]
        pairs.append(("object-obstacle", n, None, z))
    pairs += [("agent-agent", i, j, None) for i in range(n) for j in range(i + 1, n)]
    return pairs


def pair_name(scenario: Scenario, pair: tuple[str, int, int | None, int | None]) -> str:
    """Readable name of a collision pair."""
    names = [a.name for a in scenario.agents] + ["object"]
    _, a, b, z = pair
    other = scenario.obstacles[z].name if z is not None else names[b]
    return f"{names[a]} / {other}"


def state_constraints(scenario: Scenario, system: System) -> ConstraintSet:
    """The state constraint set X of the paper, plus joint and joint-speed bounds."""
    x = system.x_sym
    x_O, _, q = system.split(x)
    centers, shapes_inv = system.body_expr
    exprs, lo, hi, names, kinds = [], [], [], [], []

    def add(expr, lower, upper, name, kind):
        exprs.append(expr)
        lo.append(lower)
        hi.append(upper)
        names.append(name)
        kinds.append(kind)

    Q_body_local = [np.linalg.inv(a.body.shape) for a in system.agents]
    Q_body_local.append(np.linalg.inv(system.object.body.shape))
    method = scenario.controller.collision
    for pair in collision_pairs(scenario):
        kind, a, b, z = pair
        if z is not None:
            obs = scenario.obstacles[z]
            Q_z = np.linalg.inv(obs.shape)
            ratio = trace_ratio(Q_body_local[a], Q_z)
            g = ellipsoid_separation(centers[a], shapes_inv[a], ca.DM(obs.center), ca.DM(Q_z), ratio, method)
        else:
            ratio = trace_ratio(Q_body_local[a], Q_body_local[b])
            g = ellipsoid_separation(centers[a], shapes_inv[a], centers[b], shapes_inv[b], ratio, method)
        add(g, 0.0, np.inf, f"clearance {pair_name(scenario, pair)}", kind)
    theta_max = scenario.theta_max
    if "theta" in scenario.task:
        add(x_O[scenario.task.index("theta")], -theta_max, theta_max, "object theta", "theta")
    for i, a in enumerate(scenario.agents):
        qi = q[system.q_slices[i]]
        if "theta" in a.base.dofs:
            add(qi[a.base.dofs.index("theta")], -theta_max, theta_max, f"{a.name} base theta", "theta")
    det = system.manipulability(q)
    qdot = system.qdot(x)
    q_lo, q_hi = scenario.q_bounds()
    names_q = system.state_names[2 * system.m :]
    for i, a in enumerate(scenario.agents):
        add(det[i], a.det_min, np.inf, f"{a.name} det(J J^T)", "singularity")
    for k, name in enumerate(names_q):
        if np.isfinite(q_lo[k]) or np.isfinite(q_hi[k]):
            add(q[k], q_lo[k], q_hi[k], f"{name} joint bound", "joint")
    qdot_max = scenario.qdot_max()
    for k, name in enumerate(names_q):
        add(qdot[k], -qdot_max[k], qdot_max[k], f"{name} speed bound", "velocity")
    fn = ca.Function("state_constraints", [x], [ca.vertcat(*exprs)], ["x"], ["g"], CALL_DERIVATIVES)
    return ConstraintSet(fn, np.array(lo, float), np.array(hi, float), names, kinds)


def input_constraints(
    scenario: Scenario, system: System
) -> tuple[np.ndarray, np.ndarray, ConstraintSet | None]:
    """The input set U: box bounds on u, and for ``input_set: torque`` the joint torques.

    ``box``: ``|u_ij| <= u_max_j`` (the paper's scenarios). ``torque``: the joint torques
    ``tau_i = J_i^T u_i`` of Problem 1 bounded componentwise by u_max, exactly
    (the paper's norm bound on u_i approximates this).
    """
    u_max = np.concatenate([a.bounds.u_max for a in scenario.agents])
    if scenario.controller.input_set == "box":
        return -u_max, u_max, None
    x, u = system.x_sym, system.u_sym
    _, _, q = system.split(x)
    taus = []
    for i, a in enumerate(system.agents):
        J = system.agent_terms[i](q[system.q_slices[i]], ca.DM.zeros(a.chain.nq))[0]
        taus.append(J.T @ u[i * system.m : (i + 1) * system.m])
    fn = ca.Function("torques", [x, u], [ca.vertcat(*taus)], ["x", "u"], ["tau"], CALL_DERIVATIVES)
    names = [f"{n} torque" for n in system.state_names[2 * system.m :]]
    cs = ConstraintSet(fn, -u_max, u_max, names, ["torque"] * len(names))
    big = np.full_like(u_max, np.inf)
    return -big, big, cs


def state_constraint_report(scenario: Scenario, x: np.ndarray) -> list[str]:
    """Messages for every state constraint that x violates (used to validate scenarios).

    Joint bounds are strict, as the paper's (eps < a < pi/2 - eps): a state on one is rejected.
    """
    cs = scenario.state_set
    g = np.array(cs.function(x)).ravel()
    messages = [
        f"{name} = {value:.6g} is outside [{lo:.6g}, {hi:.6g}]"
        + (" (a body starts inside an obstacle or another body)" if "clearance" in name else "")
        for name, value, lo, hi in cs.violations(g)
    ]
    kinds = np.array(cs.kinds)
    on_bound = (kinds == "joint") & ((g == cs.lower) | (g == cs.upper))
    messages += [
        f"{cs.names[k]} = {g[k]:.6g} is on its bound [{cs.lower[k]:.6g}, {cs.upper[k]:.6g}]; "
        "joint bounds are strict"
        for k in np.nonzero(on_bound)[0]
    ]
    return messages
