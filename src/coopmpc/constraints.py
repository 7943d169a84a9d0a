"""State and input constraints of Problem 1 as CasADi expressions (sets X, E and U).

One :class:`ConstraintSet` serves the optimal control problem (at every shooting
node), the validation of a problem (initial and desired states) and the audit of a
result (at every recorded point). Its function ``g(x, env)`` takes the obstacles as a
runtime parameter ``env`` (:func:`obstacle_env`: each obstacle's centre and inverse
shape matrix), so moved, resized or moving obstacles need no new code; the bounds are
numbers (:class:`Limits`), changed without touching the function. What is fixed is
the structure: the team, the number of obstacles, the collision formulation, and which
joints are bounded.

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

from dataclasses import dataclass, replace
from typing import Literal

import casadi as ca
import numpy as np

from coopmpc.codegen import NumpyCall
from coopmpc.geometry import contact_function_maximum
from coopmpc.system import CALL_DERIVATIVES, System

COLLISION_KINDS = ("agent-obstacle", "object-obstacle", "agent-agent")
CollisionMethod = Literal["exact", "conservative"]


def minkowski_outer_shape(Q_a: ca.SX, Q_b: ca.SX, ratio: float) -> ca.SX:
    """Q of an ellipsoid containing E(0, Q_a) + E(0, Q_b); ratio = p > 0."""
    return (1 + 1 / ratio) * Q_a + (1 + ratio) * Q_b


def ellipsoid_separation(
    c_a: ca.SX, Q_a: ca.SX, c_b: ca.SX, Q_b: ca.SX, ratio: ca.SX | float, method: CollisionMethod = "exact"
) -> ca.SX:
    """h with h >= 0 iff (exact) or only if (conservative) the ellipsoids are disjoint (module doc)."""
    d = c_a - c_b
    if method == "exact":
        return contact_function_maximum(d, Q_a, Q_b)[0] - 1
    return ca.dot(d, ca.solve(minkowski_outer_shape(Q_a, Q_b, ratio), d)) - 1


def trace_ratio(Q_a: ca.SX | np.ndarray, Q_b: ca.SX | np.ndarray) -> ca.SX:
    """p = sqrt(tr Q_a / tr Q_b), the trace-minimising choice of the outer bound."""
    return ca.sqrt(ca.trace(Q_a) / ca.trace(Q_b))


#: Entries of one obstacle in ``env``: centre (3), then its inverse shape matrix Q = P^-1 (9).
OBSTACLE_ENV = 12


def obstacle_env(centers: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """env for obstacles with these centres (Z, 3) and shape matrices P (Z, 3, 3)."""
    centers = np.asarray(centers, float).reshape(-1, 3)
    shapes = np.asarray(shapes, float).reshape(-1, 3, 3)
    return (
        np.concatenate([np.r_[c, np.linalg.inv(P).ravel()] for c, P in zip(centers, shapes, strict=True)])
        if len(centers)
        else np.zeros(0)
    )


@dataclass(frozen=True)
class Limits:
    """The numeric bounds of Problem 1, changeable at run time without a rebuild.

    ``q_lower``/``q_upper``/``qdot_max`` (one per joint, inf where unbounded),
    ``u_max`` (one per input), ``det_min`` (one per agent), ``theta_max`` and ``backoff``
    (the OCP tightens every state bound by ``backoff * |bound|``, by ``backoff`` for a zero one).
    """

    q_lower: np.ndarray
    q_upper: np.ndarray
    qdot_max: np.ndarray
    u_max: np.ndarray
    det_min: np.ndarray
    theta_max: float
    backoff: float = 0.0

    def changed(self, **values: object) -> Limits:
        """A copy with some entries replaced (arrays as given, checked for their length); itself
        when nothing is replaced."""
        if not values:
            return self
        for key, value in values.items():
            old = getattr(self, key)
            if isinstance(old, np.ndarray):
                new = np.asarray(value, float)
                if new.shape != old.shape:
                    raise ValueError(f"limits.{key} needs {old.size} entries, got {new.size}")
                values[key] = new
        return replace(self, **values)


def bound_scale(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The size of each row's bounds: its largest finite bound in magnitude, 1 if none or zero
    (what relative margins, slacks and tightenings are measured in)."""
    bounds = np.abs(np.stack([lower, upper]))
    bounds[~np.isfinite(bounds)] = 0.0
    scale = bounds.max(axis=0)
    return np.where(scale > 0, scale, 1.0)


#: The largest share of a state row's room that ``Situation.state_margin`` may take: of a
#: two-sided row's interval (both sides together; a speed bound of +-1 keeps at least
#: +-0.5), of a one-sided row's bound size. Half, not less: on paper-1 with the object 30 %
#: lighter, rti's elbow speeds chatter sample to sample and the one-step prediction errors
#: ask for 0.79 of a speed bound; a cap at a quarter let them cross it by 10 %.
MAX_STATE_MARGIN = 0.5


def margin_cap(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The largest margin each row's bounds may move in by, per side: :data:`MAX_STATE_MARGIN`
    of half a two-sided row's interval (what stays is that share of it), of a one-sided
    row's bound size."""
    two_sided = np.isfinite(lower) & np.isfinite(upper)
    with np.errstate(invalid="ignore"):
        half_width = np.where(two_sided, 0.5 * (upper - lower), bound_scale(lower, upper))
    return MAX_STATE_MARGIN * half_width


def relative_margins(
    g: np.ndarray, lower: np.ndarray, upper: np.ndarray, scale: np.ndarray | None = None
) -> np.ndarray:
    """Each row's distance to its nearer bound over :func:`bound_scale` (``scale``, if the caller
    has it already): negative where violated."""
    scale = bound_scale(lower, upper) if scale is None else scale
    with np.errstate(invalid="ignore"):
        return np.minimum(g - lower, upper - g) / scale


@dataclass(frozen=True)
class ConstraintSet:
    """g(x, env) with lower <= g <= upper; one name and kind per entry (``scale``: each row's
    :func:`bound_scale`)."""

    function: ca.Function
    lower: np.ndarray
    upper: np.ndarray
    names: list[str]
    kinds: list[str]
    env0: np.ndarray  # the obstacles the set was built with (for calls without an env)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_numeric", NumpyCall(self.function))
        object.__setattr__(self, "scale", bound_scale(self.lower, self.upper))

    def __call__(self, x: np.ndarray, env: np.ndarray | None = None) -> np.ndarray:
        """g at one state (numeric), the obstacles ``env`` (default: as built)."""
        return self._numeric(x, self.env0 if env is None else env)[0]

    def tightened(self, backoff: float) -> tuple[np.ndarray, np.ndarray]:
        """Bounds moved inwards by ``backoff * |bound|`` (by ``backoff`` for a zero bound, such
        as a clearance): a margin for the mismatch between the prediction and the plant
        and for the motion between the points where the OCP checks them."""
        lo, hi = self.lower.copy(), self.upper.copy()
        fin_lo, fin_hi = np.isfinite(lo), np.isfinite(hi)
        lo[fin_lo] += backoff * np.where(lo[fin_lo] == 0, 1.0, np.abs(lo[fin_lo]))
        hi[fin_hi] -= backoff * np.where(hi[fin_hi] == 0, 1.0, np.abs(hi[fin_hi]))
        return lo, hi

    def rows_function(self, rows: tuple[int, ...], label: str) -> ca.Function:
        """g(x, env)[rows] alone, inlined, named ``<g's name>_<label>``: only what those rows
        depend on is evaluated. Calls of it are differentiated through those rows of g's own
        Jacobian, as calls of g are (``jac_penalty`` 0): without that, CasADi generates a
        forward derivative for every number of directions it meets (tiago-3-table's
        linearisation with the midpoints: 50 MB of C)."""
        x, env = (ca.SX.sym(self.function.name_in(k), self.function.size1_in(k)) for k in range(2))
        rows = list(rows)
        g = self.function(x, env)
        jac_x, jac_env = self.function.jacobian()(x, env, g)
        name = f"{self.function.name()}_{label}"
        jacobian = ca.Function(
            f"jac_{name}",
            [x, env, ca.SX.sym("out_g", len(rows))],
            [jac_x[rows, :], jac_env[rows, :]],
            ["x", "env", "out_g"],
            ["jac_g_x", "jac_g_env"],
        )
        options = {**CALL_DERIVATIVES, "custom_jacobian": jacobian}
        return ca.Function(name, [x, env], [g[rows]], ["x", "env"], ["g"], options)

    def margins(self, g: np.ndarray) -> np.ndarray:
        """Each row's relative distance to its nearer bound (:func:`relative_margins`); g one
        state's rows, or several states' as columns."""
        if np.ndim(g) == 2:
            return relative_margins(g, self.lower[:, None], self.upper[:, None], self.scale[:, None])
        return relative_margins(g, self.lower, self.upper, self.scale)

    def nearest(self, g: np.ndarray, count: int = 3) -> list[tuple[str, float]]:
        """(name, relative margin) of the ``count`` rows nearest to (or furthest beyond) their bounds."""
        m = self.margins(np.ravel(g))
        order = np.argsort(m)[:count]
        return [(self.names[k], float(m[k])) for k in order]

    def violations(self, g: np.ndarray, tol: float = 0.0) -> list[tuple[str, float, float, float]]:
        """(name, value, lower, upper) of every entry outside its bounds by more than tol."""
        g = np.ravel(g)
        bad = np.nonzero((g < self.lower - tol) | (g > self.upper + tol))[0]
        return [(self.names[k], float(g[k]), float(self.lower[k]), float(self.upper[k])) for k in bad]

    def with_limits(self, system: System, limits: Limits) -> ConstraintSet:
        """The same rows with the bounds of ``limits``."""
        lower, upper = _state_bounds(system, limits, self.kinds)
        return replace(self, lower=lower, upper=upper)


def row_rates(cs: ConstraintSet, system: System) -> ca.Function:
    """The state rows' time derivatives as affine functions of the object's acceleration a.

    ``(x, env, env_rate) -> (g, dg, Dg, ddg, Ddg)`` with ``g' = dg + Dg a`` and, for a row that
    does not depend on the object's velocity (every kind but the joint speeds),
    ``g'' = ddg + Ddg a``: the state moves as ``x' = drift(x) + [0; a; 0]``
    (:attr:`System.drift`) and the obstacles' centres at ``env_rate`` (their predicted velocity,
    zero in the shape entries).
    """
    x, env, env_rate = system.x_sym, *(ca.SX.sym(n, cs.function.size1_in(1)) for n in ("env", "env_rate"))
    m = system.m
    v = x[m : 2 * m]
    g = cs.function(x, env)
    z, z_rate = ca.vertcat(x, env), ca.vertcat(system.drift(x), env_rate)
    dg = ca.jtimes(g, z, z_rate)
    ddg = ca.jtimes(dg, z, z_rate)
    return ca.Function(
        "row_rates",
        [x, env, env_rate],
        [g, dg, ca.jacobian(g, v), ddg, ca.jacobian(dg, v)],
        ["x", "env", "env_rate"],
        ["g", "dg", "Dg", "ddg", "Ddg"],
    )


def collision_pairs(n_agents: int, n_obstacles: int) -> list[tuple[str, int, int | None, int | None]]:
    """(kind, body a, body b, obstacle) for every constrained pair of Problem 1, items 1-3.

    Bodies are indexed as in :meth:`System.body_names` (agents, then the object).
    """
    n = n_agents
    pairs = []
    for z in range(n_obstacles):
        pairs += [("agent-obstacle", i, None, z) for i in range(n)]
        pairs.append(("object-obstacle", n, None, z))
    pairs += [("agent-agent", i, j, None) for i in range(n) for j in range(i + 1, n)]
    return pairs


def pair_name(body_names: list[str], obstacle_names: list[str], pair: tuple) -> str:
    """Readable name of a collision pair."""
    _, a, b, z = pair
    other = obstacle_names[z] if z is not None else body_names[b]
    return f"{body_names[a]} / {other}"


def _theta_rows(system: System) -> list[tuple[int, str]]:
    """(index in x, name) of the Euler angles theta bounded by theta_max (Problem 1, items 4-5)."""
    rows = []
    if "theta" in system.task:
        rows.append((system.task.index("theta"), "object theta"))
    offset = 2 * system.m
    for i, agent in enumerate(system.agents):
        names = agent.chain.joint_names
        if "base_theta" in names:
            rows.append(
                (offset + system.q_slices[i].start + names.index("base_theta"), f"{agent.name} base theta")
            )
    return rows


def _state_bounds(system: System, limits: Limits, kinds: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the rows of kinds ``kinds`` (as :func:`state_constraints` lays them out) from ``limits``."""
    bounded = [
        k for k in range(system.nq) if np.isfinite(limits.q_lower[k]) or np.isfinite(limits.q_upper[k])
    ]
    joint_rows = kinds.count("joint")
    if len(bounded) != joint_rows:
        raise ValueError(
            f"limits bound {len(bounded)} joints but the constraint set was built with {joint_rows}: "
            "which joints are bounded is part of the structure; build the problem anew to change it"
        )
    n_clear = sum(k in COLLISION_KINDS for k in kinds)
    lo = [0.0] * n_clear + [-limits.theta_max] * kinds.count("theta")
    hi = [np.inf] * n_clear + [limits.theta_max] * kinds.count("theta")
    lo += list(np.asarray(limits.det_min, float))
    hi += [np.inf] * system.n_agents
    lo += [limits.q_lower[k] for k in bounded]
    hi += [limits.q_upper[k] for k in bounded]
    lo += list(-np.asarray(limits.qdot_max, float))
    hi += list(np.asarray(limits.qdot_max, float))
    return np.array(lo, float), np.array(hi, float)


def row_block_jacobian(rows: list[ca.SX], kinds: list[str], wrt: list[ca.SX]) -> list[ca.SX]:
    """The Jacobians of the stacked rows with respect to each of ``wrt``, formed block by block
    over the runs of rows of one kind and stacked.

    CasADi's AD chooses one mode and one seeding for a whole expression; the rows of one kind
    share their structure (the collision rows are scalar functions of a few bodies, the speed
    rows of each agent the columns of its H_i), so choosing per kind costs less: 2.2x fewer
    operations than the Jacobian of all the rows at once on tiago-3-table's 76 rows.
    """
    z = ca.vertcat(*wrt)
    blocks, start = [], 0
    for end in range(1, len(rows) + 1):
        if end == len(rows) or kinds[end] != kinds[start]:
            blocks.append(ca.jacobian(ca.vertcat(*rows[start:end]), z))
            start = end
    offsets = np.cumsum([0] + [w.shape[0] for w in wrt]).tolist()
    return ca.horzsplit(ca.vertcat(*blocks), offsets)


def state_constraints(
    system: System,
    obstacle_names: list[str],
    limits: Limits,
    method: CollisionMethod = "exact",
    env0: np.ndarray | None = None,
) -> ConstraintSet:
    """The state constraint set X of the paper, plus joint and joint-speed bounds.

    Rows, in order: the clearance of every collision pair (:func:`collision_pairs`), the
    bounded Euler angles theta, det(J_i J_i^T) of every agent, the bounded joints, and every
    joint speed. ``env`` holds :data:`OBSTACLE_ENV` entries per obstacle.
    """
    x = system.x_sym
    env = ca.SX.sym("env", OBSTACLE_ENV * len(obstacle_names))
    x_O, _, q = system.split(x)
    centers, shapes_inv = system.body_expr
    exprs, names, kinds = [], [], []

    def add(expr, name, kind):
        exprs.append(expr)
        names.append(name)
        kinds.append(kind)

    Q_body_local = [np.linalg.inv(a.body.shape) for a in system.agents]
    Q_body_local.append(np.linalg.inv(system.object.body.shape))
    body_names = system.body_names()
    for pair in collision_pairs(system.n_agents, len(obstacle_names)):
        kind, a, b, z = pair
        if z is not None:
            block = env[OBSTACLE_ENV * z : OBSTACLE_ENV * (z + 1)]
            c_z, Q_z = block[:3], ca.reshape(block[3:], 3, 3)
            ratio = trace_ratio(Q_body_local[a], Q_z)
            g = ellipsoid_separation(centers[a], shapes_inv[a], c_z, Q_z, ratio, method)
        else:
            ratio = float(trace_ratio(Q_body_local[a], Q_body_local[b]))
            g = ellipsoid_separation(centers[a], shapes_inv[a], centers[b], shapes_inv[b], ratio, method)
        add(g, f"clearance {pair_name(body_names, obstacle_names, pair)}", kind)
    for k, name in _theta_rows(system):
        add(x[k], name, "theta")
    det = system.manipulability(q)
    qdot = system.qdot(x)
    names_q = system.state_names[2 * system.m :]
    for i, a in enumerate(system.agents):
        add(det[i], f"{a.name} det(J J^T)", "singularity")
    for k, name in enumerate(names_q):
        if np.isfinite(limits.q_lower[k]) or np.isfinite(limits.q_upper[k]):
            add(q[k], f"{name} joint bound", "joint")
    for k, name in enumerate(names_q):
        add(qdot[k], f"{name} speed bound", "velocity")
    g = ca.vertcat(*exprs)
    jacobian = ca.Function(
        "jac_state_constraints",
        [x, env, ca.SX.sym("out_g", g.shape[0])],
        row_block_jacobian(exprs, kinds, [x, env]),
        ["x", "env", "out_g"],
        ["jac_g_x", "jac_g_env"],
    )
    fn = ca.Function(
        "state_constraints",
        [x, env],
        [g],
        ["x", "env"],
        ["g"],
        {**CALL_DERIVATIVES, "custom_jacobian": jacobian},
    )
    lower, upper = _state_bounds(system, limits, kinds)
    env0 = np.zeros(env.shape[0]) if env0 is None else np.asarray(env0, float)
    return ConstraintSet(fn, lower, upper, names, kinds, env0)


def input_constraints(
    system: System, limits: Limits, input_set: Literal["box", "torque"] = "box"
) -> tuple[np.ndarray, np.ndarray, ConstraintSet | None]:
    """The input set U: box bounds on u, and for ``input_set: torque`` the joint torques.

    ``box``: ``|u_ij| <= u_max_j`` (the paper's scenarios). ``torque``: the joint torques
    ``tau_i = J_i^T u_i`` of Problem 1 bounded componentwise by u_max, exactly
    (the paper's norm bound on u_i approximates this).
    """
    u_lo, u_hi, tau_lo, tau_hi = input_bounds(limits, input_set)
    if input_set == "box":
        return u_lo, u_hi, None
    x, u = system.x_sym, system.u_sym
    _, _, q = system.split(x)
    taus = []
    for i, a in enumerate(system.agents):
        J = system.agent_terms[i](q[system.q_slices[i]], ca.DM.zeros(a.chain.nq))[0]
        taus.append(J.T @ u[i * system.m : (i + 1) * system.m])
    fn = ca.Function("torques", [x, u], [ca.vertcat(*taus)], ["x", "u"], ["tau"], CALL_DERIVATIVES)
    names = [f"{n} torque" for n in system.state_names[2 * system.m :]]
    cs = ConstraintSet(fn, tau_lo, tau_hi, names, ["torque"] * len(names), np.zeros(0))
    return u_lo, u_hi, cs


def input_bounds(
    limits: Limits, input_set: Literal["box", "torque"] = "box"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(u lower, u upper, torque lower, torque upper) of the input set U (numbers, no model):
    ``box`` bounds u by ``±u_max`` (no torque rows), ``torque`` the torques by it (u free)."""
    u_max = np.asarray(limits.u_max, float)
    free = np.full_like(u_max, np.inf)
    if input_set == "box":
        return -u_max, u_max, np.zeros(0), np.zeros(0)
    return -free, free, -u_max, u_max


def state_constraint_report(cs: ConstraintSet, x: np.ndarray, env: np.ndarray | None = None) -> list[str]:
    """Messages for every state constraint that x violates (used to validate problems).

    Joint bounds are strict, as the paper's (eps < a < pi/2 - eps): a state on one is rejected.
    """
    g = cs(x, env)
    messages = [
        f"{name} = {value:.6g} is outside [{lo:.6g}, {hi:.6g}]"
        + (" (the bodies overlap)" if "clearance" in name else "")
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
