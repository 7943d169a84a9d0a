"""The global guide: a collision-free way for the whole team from start to goal, made into a
dynamically feasible reference that the short-horizon NMPC tracks (docs/guide.md).

The NMPC sees T_p = 0.3-0.5 s ahead and has no notion of a way round an obstacle; the paper's
convergence result (Theorem 1) holds only from states where its problem is feasible. The
guide supplies the missing global view in three steps:

1. **Path** (:func:`plan_path`): a sampling-based planner of OMPL over the object's position
   in the plane. Each position places the whole team (:class:`Placement`: the start's
   formation moved with the object, the rest of the pose interpolated from start to goal,
   the joints by the coupled inverse kinematics), and a position is free when every state
   constraint of the OCP holds there at rest (the exact ellipsoid test of every collision
   pair, grown by ``inflation``, the joint, singularity and Euler-angle bounds).
2. **Reference**: the path timed by a trapezoidal speed profile and placed
   (:func:`kinematic_reference`), then a long-horizon OCP on the same model (the coarse
   interval ``interval``, every constraint) solved by ``ipopt`` from it
   (:func:`optimise_reference`): x_ref(t), u_ref(t). Both run in a :class:`PlanningJob`
   (:func:`planned` waits for one).
3. **Tracking** (:class:`Guide`): at every sample the OCP's cost tracks the reference over
   its horizon (:meth:`~coopmpc.ocp.OptimalControlProblem.set_reference`, parameters only),
   the reference's clock waits for the team when it lags, and past the reference's end the
   cost is the paper's regulation to the goal. When the team stops making progress, leaves
   the reference or an obstacle moves onto it, a new guide is planned from the current state
   in a background process while the loop goes on, and taken when ready (its kinematic
   reference first, then the optimised one).

When no path is found (:class:`NoPathError`), the error names the obstacles that block the
way, found by planning again without each of them.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from coopmpc.constraints import (
    COLLISION_KINDS,
    ConstraintSet,
    bound_scale,
    collision_pairs,
    input_bounds,
    obstacle_env,
)
from coopmpc.ocp import OcpConfig, OptimalControlProblem, Situation
from coopmpc.scenario import ScenarioError
from coopmpc.system import System

if TYPE_CHECKING:
    from coopmpc.build import Problem

_SEEDED = False

#: How many obstacles (those that rejected the most placements) a failed plan is tried without.
PROBES = 5

#: The planners offered by name (OMPL's geometric planners).
PLANNERS = ("rrtconnect", "rrtstar", "informedrrtstar", "prmstar", "bitstar")


@dataclass(frozen=True)
class GuideSettings:
    """The guide's options (scenario ``guide:``, docs/guide.md).

    ``planner`` one of :data:`PLANNERS`; ``time_limit`` s of planning (the asymptotically
    optimal planners use all of it, ``rrtconnect`` stops at its first path); ``resolution`` m
    between the collision checks along a path; ``replan_after`` s of simulated time without
    progress before a new guide is planned (0: never); ``inflation`` the factor every body and
    obstacle ellipsoid is grown by for the path and the reference (at most what the start and
    goal leave); ``speed`` m/s of the object along the path (None: half the slowest base
    speed bound); ``interval`` s, the reference's coarse interval; ``deviation`` m from the
    reference that asks for a new guide; ``seed`` of the planner's random numbers;
    ``optimise_time_limit`` s of IPOPT for the reference (the kinematic one is kept if it runs out).
    """

    planner: str = "rrtconnect"
    time_limit: float = 5.0
    resolution: float = 0.05
    replan_after: float = 5.0
    inflation: float = 1.1
    speed: float | None = None
    interval: float = 0.5
    deviation: float = 1.0
    seed: int = 0
    optimise_time_limit: float = 120.0


class NoPathError(ScenarioError):
    """No collision-free way for the team was found; the message names what blocks it (raised
    before the run: nothing is computed that would be lost)."""


@dataclass
class GuideContext:
    """What planning needs of a problem (a plain bundle, inherited by a replanning process)."""

    system: System
    config: OcpConfig
    situation: Situation
    obstacle_names: list[str]
    state_set: ConstraintSet
    x_goal: np.ndarray
    q_start: np.ndarray  # the formation the team keeps (the start's)
    pose_start: np.ndarray
    settings: GuideSettings
    initial_margin: float = 0.05  # the controller's error_margin.initial

    @classmethod
    def of(cls, problem: Problem, settings: GuideSettings) -> GuideContext:
        m = problem.system.m
        return cls(
            problem.system,
            problem.config,
            problem.situation,
            list(problem.obstacle_names),
            problem.state_set,
            problem.x_des.copy(),
            problem.x0[2 * m :].copy(),
            problem.x0[:m].copy(),
            settings,
            problem.error_margin[2],
        )


# ---------------------------------------------------------------------------- placing the team
class Placement:
    """The team's state at rest for an object position (x, y) in the plane.

    The other pose coordinates go from the start's to the goal's with the position's progress
    s along the straight line from start to goal; the joints start from the formation at the
    start moved with the object (the bases' x and y joints shifted) and are made exact by the
    coupled inverse kinematics (:meth:`~coopmpc.system.System.inverse_kinematics`).
    """

    def __init__(self, ctx: GuideContext, start_xy: np.ndarray) -> None:
        system = ctx.system
        self.system = system
        self.ix, self.iy = system.task.index("x"), system.task.index("y")
        m = system.m
        self.pose_goal, self.q_goal = ctx.x_goal[:m], ctx.x_goal[2 * m :]
        self.pose_start, self.q_start = ctx.pose_start, ctx.q_start
        self.start_xy = np.asarray(start_xy, float)
        names = system.state_names[2 * m :]  # the joints, "agent.joint"
        self.shift = {axis: [k for k, n in enumerate(names) if n.endswith(f".base_{axis}")] for axis in "xy"}

    def progress(self, xy: np.ndarray) -> float:
        """s in [0, 1]: how far along the straight line from start to goal xy lies."""
        d = self.pose_goal[[self.ix, self.iy]] - self.start_xy
        return float(np.clip(np.dot(xy - self.start_xy, d) / max(d @ d, 1e-12), 0.0, 1.0))

    def pose(self, xy: np.ndarray) -> np.ndarray:
        s = self.progress(xy)
        pose = self.pose_start + s * (self.pose_goal - self.pose_start)
        pose[self.ix], pose[self.iy] = xy
        return pose

    def state(self, xy: np.ndarray, q_seed: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """(x at rest, inverse kinematics residual) at the object position xy."""
        xy = np.asarray(xy, float)
        pose = self.pose(xy)
        if q_seed is None:
            s = self.progress(xy)
            q_seed = self.q_start + s * (self.q_goal - self.q_start)
            for axis, rows in self.shift.items():
                i = self.ix if axis == "x" else self.iy
                q_seed[rows] = self.q_start[rows] + pose[i] - self.pose_start[i]
        x = self.system.state(pose, np.zeros(self.system.m), q_seed)
        residual = float(np.linalg.norm(np.array(self.system.grasp_residual(x))))
        if residual <= 1e-10:  # the moved formation holds the object already (one evaluation)
            return x, residual
        q, residual = self.system.inverse_kinematics(pose, q_seed)
        return self.system.state(pose, np.zeros(self.system.m), q), residual


def guide_margin(ctx: GuideContext, cs: ConstraintSet, env: np.ndarray, ends: list[np.ndarray]) -> np.ndarray:
    """How far inside the OCP's bounds (tightened by ``backoff``) the guide keeps every state row:
    the clearances at the ellipsoids grown by ``inflation`` (h = F* - 1 >= inflation^2 - 1), the
    other rows at the controller's first error margin (``error_margin.initial`` of the bound's
    size), and never more than half of what the start or the goal leave."""
    lo, hi = cs.tightened(ctx.situation.limits.backoff)
    collision = np.array([k in COLLISION_KINDS for k in cs.kinds])
    wanted = np.where(
        collision, ctx.settings.inflation**2 - 1 - lo, ctx.initial_margin * bound_scale(cs.lower, cs.upper)
    )
    g = np.array([cs(x, env) for x in ends])
    room = np.min(np.minimum(g - lo, hi - g), axis=0)
    return np.clip(np.minimum(wanted, 0.5 * room), 0.0, None)


class FreeSpace:
    """Whether the team placed at an object position meets every state constraint, and which
    obstacle (or bound) stops it where it does not (counted, for :class:`NoPathError`)."""

    def __init__(self, ctx: GuideContext, placement: Placement, centers: np.ndarray, ends: list[np.ndarray]):
        s = ctx.situation
        self.placement = placement
        self.cs = ctx.state_set.with_limits(ctx.system, s.limits)
        self.env = obstacle_env(centers, s.obstacle_shape)
        lo, hi = self.cs.tightened(s.limits.backoff)
        margin = guide_margin(ctx, self.cs, self.env, ends)
        # the team is where it is: a row the start already has beyond its tightened bound may stay so
        # (to within rounding: a rigid formation keeps such a row constant along the way)
        g0 = self.cs(ends[0], self.env)
        self.lower, self.upper = np.minimum(lo + margin, g0 - 1e-6), np.maximum(hi - margin, g0 + 1e-6)
        self.tightened = (lo, hi)  # the controller's own bounds
        pairs = collision_pairs(ctx.system.n_agents, len(ctx.obstacle_names))
        self.blocker = [ctx.obstacle_names[pair[3]] if pair[3] is not None else None for pair in pairs] + [
            None
        ] * (len(lo) - len(pairs))
        self.blocked: dict[str, int] = {}
        self.checks = 0
        self.ignored: set[str] = set()
        self.box = self._box(ctx, centers, ends[0], ends[1])

    @staticmethod
    def _box(ctx: GuideContext, centers: np.ndarray, x_start: np.ndarray, x_goal: np.ndarray):
        """Where the planner searches (x, y): start, goal and every obstacle, grown by the team's
        reach (the furthest body surface from the object at the start) and 1 m, so that every way
        round the obstacles lies inside."""
        system = ctx.system
        ix, iy = system.task.index("x"), system.task.index("y")
        body_c, body_P, _ = (np.array(v) for v in system.bodies(x_start))
        body_P = body_P.reshape(-1, 3, 3)
        axes = [1 / np.sqrt(np.linalg.eigvalsh(P).min()) for P in body_P]  # largest semi-axis
        reach = max(np.linalg.norm(c[:2] - x_start[[ix, iy]]) + a for c, a in zip(body_c, axes, strict=True))
        points = [x_start[[ix, iy]], x_goal[[ix, iy]]]
        for c, P in zip(centers, ctx.situation.obstacle_shape, strict=True):
            r = 1 / np.sqrt(np.linalg.eigvalsh(P).min())
            points += [c[:2] - r, c[:2] + r]
        points = np.array(points)
        return points.min(axis=0) - reach - 1.0, points.max(axis=0) + reach + 1.0

    def free(self, xy: np.ndarray) -> bool:
        self.checks += 1
        x, residual = self.placement.state(xy)
        if residual > 1e-9:
            self._count("the grasps (no joints hold the object there)")
            return False
        g = self.cs(x, self.env)
        bad = (g < self.lower) | (g > self.upper)
        for k in np.nonzero(bad)[0]:
            name = self.blocker[k]
            if name is None or name not in self.ignored:
                self._count(name if name is not None else self.cs.names[k])
                return False
        return True

    def _count(self, what: str) -> None:
        self.blocked[what] = self.blocked.get(what, 0) + 1


# ---------------------------------------------------------------------------- the path
@dataclass
class GuidePath:
    """A collision-free polyline of object positions (n, 2), densified at ``resolution``."""

    xy: np.ndarray
    plan_time: float
    planner: str
    checks: int

    @property
    def length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1)))


def _search(
    space_check: FreeSpace, start: np.ndarray, goal: np.ndarray, settings: GuideSettings, time_limit: float
) -> np.ndarray | None:
    """One OMPL query: the simplified path's vertices (n, 2), or None."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    global _SEEDED
    if not _SEEDED:  # OMPL takes its seed once per process, before its first random number
        ou.RNG.setSeed(settings.seed + 1)
        _SEEDED = True
    space = ob.RealVectorStateSpace(2)
    lo, hi = space_check.box
    bounds = ob.RealVectorBounds(2)
    for k in range(2):
        bounds.setLow(k, float(lo[k]))
        bounds.setHigh(k, float(hi[k]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(lambda s: space_check.free(np.array([s[0], s[1]])))
    si.setStateValidityCheckingResolution(settings.resolution / space.getMaximumExtent())
    si.setup()
    a, b = space.allocState(), space.allocState()
    space.copyFromReals(a, [float(v) for v in start])
    space.copyFromReals(b, [float(v) for v in goal])
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(a, b)
    planner = {
        "rrtconnect": og.RRTConnect,
        "rrtstar": og.RRTstar,
        "informedrrtstar": og.InformedRRTstar,
        "prmstar": og.PRMstar,
        "bitstar": og.BITstar,
    }[settings.planner](si)
    planner.setProblemDefinition(pdef)
    planner.setup()
    planner.solve(float(time_limit))
    if not pdef.hasExactSolution():
        return None
    path = pdef.getSolutionPath()
    og.PathSimplifier(si).simplifyMax(path)
    return np.array([[path.getState(i)[0], path.getState(i)[1]] for i in range(path.getStateCount())])


def _densified(vertices: np.ndarray, step: float) -> np.ndarray:
    """The polyline through the vertices with points at most ``step`` apart."""
    out = [vertices[0]]
    for a, b in zip(vertices[:-1], vertices[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out += [a + (b - a) * (i / n) for i in range(1, n + 1)]
    return np.array(out)


def plan_path(ctx: GuideContext, x_start: np.ndarray, centers: np.ndarray | None = None) -> GuidePath:
    """A collision-free path of the object's position from the state x_start to the goal, the
    obstacles at ``centers`` (default: the situation's). Raises :class:`NoPathError` naming
    the obstacles that block the way (the ones without which a path is found)."""
    settings = ctx.settings
    if settings.planner not in PLANNERS:
        raise NoPathError(f"guide.planner: {settings.planner!r} is none of {list(PLANNERS)}")
    system = ctx.system
    ix, iy = system.task.index("x"), system.task.index("y")
    start, goal = x_start[[ix, iy]], ctx.x_goal[[ix, iy]]
    placement = Placement(ctx, start)
    centers = ctx.situation.obstacle_center if centers is None else centers
    x_rest = system.state(x_start[: system.m], np.zeros(system.m), x_start[2 * system.m :])
    space = FreeSpace(ctx, placement, centers, [x_rest, ctx.x_goal])
    g = space.cs(ctx.x_goal, space.env)
    lo, hi = space.tightened
    outside = np.nonzero((g < lo) | (g > hi))[0]
    if len(outside):  # the regulation at the end could not settle there either
        bound = np.where(g < lo, lo, hi)
        rows = ", ".join(f"{space.cs.names[k]} is {g[k]:.3g}, its bound {bound[k]:.3g}" for k in outside[:3])
        raise NoPathError(
            f"the goal is not inside the bounds the controller keeps (tightened by backoff "
            f"{ctx.situation.limits.backoff:g}): {rows}; the controller cannot settle there. Move the goal "
            "(or what it is near); the run was not started"
        )
    t0 = time.perf_counter()
    vertices = _search(space, start, goal, settings, settings.time_limit)
    elapsed = time.perf_counter() - t0
    if vertices is not None:
        return GuidePath(_densified(vertices, settings.resolution), elapsed, settings.planner, space.checks)
    raise NoPathError(_blocking(ctx, space, start, goal, elapsed))


def _blocking(
    ctx: GuideContext, space: FreeSpace, start: np.ndarray, goal: np.ndarray, elapsed: float
) -> str:
    """Why no path: the obstacles without which one exists, else what stopped the search most."""
    counted = sorted(space.blocked.items(), key=lambda kv: -kv[1])
    obstacles = [name for name, _ in counted if name in ctx.obstacle_names][:PROBES]
    opened = []
    for name in obstacles:
        space.ignored = {name}
        if _search(space, start, goal, ctx.settings, ctx.settings.time_limit) is not None:
            opened.append(name)
    space.ignored = set()
    head = (
        f"no collision-free way for the team from {np.round(start, 2).tolist()} to "
        f"{np.round(goal, 2).tolist()} found in {elapsed:.1f} s ({ctx.settings.planner}, "
        f"{space.checks} placements checked, bodies grown by {ctx.settings.inflation:g}): "
    )
    if opened:
        return head + (
            f"{' and '.join(opened)} block{'s' if len(opened) == 1 else ''} it (without "
            f"{'it' if len(opened) == 1 else 'any one of them'} a way exists). Move or shrink "
            f"{'it' if len(opened) == 1 else 'one of them'}, or the goal; the run was not started"
        )
    top = ", ".join(f"{name} ({n} placements)" for name, n in counted[:3]) or "nothing (the search space)"
    return head + (
        f"the search was stopped most by {top}; no single obstacle opens a way (a corridor narrower "
        f"than the team, or a goal walled in). Raise guide.time_limit if a way is likely; the run was "
        f"not started"
    )


# ---------------------------------------------------------------------------- the reference
@dataclass
class Reference:
    """A reference for the NMPC: states X (M+1, nx) at t_k = k h and inputs U (M, nu) on
    the intervals; past t_M the goal, held by ``u_goal``."""

    h: float
    X: np.ndarray
    U: np.ndarray
    x_goal: np.ndarray
    u_goal: np.ndarray
    ix: int
    iy: int
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return self.h * (len(self.X) - 1)

    def state(self, t: float) -> np.ndarray:
        """x_ref(t), linear between the nodes, the goal past the end."""
        if t >= self.duration:
            return self.x_goal
        k = int(np.floor(max(t, 0.0) / self.h))
        a = max(t, 0.0) / self.h - k
        return (1 - a) * self.X[k] + a * self.X[k + 1]

    def input(self, t: float) -> np.ndarray:
        """u_ref(t), constant on each interval, the goal's holding wrench past the end."""
        if t >= self.duration:
            return self.u_goal
        return self.U[int(np.floor(max(t, 0.0) / self.h))]

    def window(self, tau: float, N: int, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, nx), U (N, nu)) over the horizon from reference time tau."""
        X = np.array([self.state(tau + k * h) for k in range(N + 1)])
        U = np.array([self.input(tau + k * h) for k in range(N)])
        return X, U

    def position(self, t: float) -> np.ndarray:
        x = self.state(t)
        return np.array([x[self.ix], x[self.iy]])

    def nearest_time(self, xy: np.ndarray, lo: float, hi: float, step: float) -> float:
        """The reference time in [lo, hi] whose position is nearest xy."""
        ts = np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / step)) + 1))
        d = [np.linalg.norm(self.position(t) - xy) for t in ts]
        return float(ts[int(np.argmin(d))])


def _timed(xy: np.ndarray, speed: float, accel: float, h: float, settle: float) -> np.ndarray:
    """Positions at t_k = k h along the polyline, a trapezoidal speed profile (speed, accel),
    then ``settle`` s at the end."""
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    L = s[-1]
    ramp = min(speed / accel, np.sqrt(L / accel))  # the time to top speed (or to half way)
    top = accel * ramp
    cruise = max(L - accel * ramp**2, 0.0) / top if top > 0 else 0.0
    T = 2 * ramp + cruise

    def along(t: float) -> float:
        if t <= ramp:
            return 0.5 * accel * t**2
        if t <= ramp + cruise:
            return 0.5 * accel * ramp**2 + top * (t - ramp)
        r = min(T - t, ramp) if t < T else 0.0
        return L - 0.5 * accel * r**2

    M = int(np.ceil((T + settle) / h))
    d = np.array([along(k * h) for k in range(M + 1)])
    return np.column_stack([np.interp(d, s, xy[:, 0]), np.interp(d, s, xy[:, 1])])


def _default_speed(ctx: GuideContext) -> float:
    """Half the slowest base speed bound (the x and y joints of the bases)."""
    system, limits = ctx.system, ctx.situation.limits
    names = system.state_names[2 * system.m :]  # the joints, "agent.joint"
    rows = [k for k, n in enumerate(names) if n.endswith((".base_x", ".base_y"))]
    bounds = limits.qdot_max[rows] if rows else limits.qdot_max
    finite = bounds[np.isfinite(bounds)]
    return 0.5 * float(finite.min()) if finite.size else 0.5


def kinematic_reference(ctx: GuideContext, path: GuidePath, x_start: np.ndarray) -> Reference:
    """The path timed by a trapezoidal speed profile and placed: the team's states along it (the
    object's velocity from the timing), held by the holding wrench; from x_start to the goal."""
    settings, system = ctx.settings, ctx.system
    m = system.m
    h = settings.interval
    speed = settings.speed or _default_speed(ctx)
    xy = _timed(path.xy, speed, speed / 2.0, h, settle=4 * h)
    placement = Placement(ctx, path.xy[0])
    X = []
    q = x_start[2 * m :]
    for p in xy:
        x, _ = placement.state(p, q)
        q = x[2 * m :]
        X.append(x)
    X = np.array(X)
    X[:, m : 2 * m] = np.gradient(X[:, :m], h, axis=0)  # the object's velocity along the timed path
    X[0], X[-1] = x_start, ctx.x_goal
    theta = ctx.situation.theta
    u_lower, u_upper, _, _ = input_bounds(ctx.situation.limits, ctx.config.input_set)
    U = np.clip([system.holding_wrench(x, theta) for x in X[:-1]], u_lower, u_upper)
    info = {
        "plan_time": path.plan_time,
        "planner": path.planner,
        "checks": path.checks,
        "path_length": path.length,
        "path": path.xy.tolist(),
        "optimise_time": 0.0,
        "optimiser_status": "not optimised (the kinematic reference)",
        "optimised": False,
        "max_slack": float("nan"),
    }
    u_goal = system.holding_wrench(ctx.x_goal, theta)
    return Reference(h, X, U, ctx.x_goal, u_goal, placement.ix, placement.iy, info)


def optimise_reference(
    ctx: GuideContext, kinematic: Reference, x_start: np.ndarray, centers: np.ndarray | None = None
) -> Reference:
    """The kinematic reference made dynamically feasible: the long-horizon OCP (the same model
    and constraints, intervals of ``interval`` s) solved by ipopt from it. When ipopt does not
    converge with every slack zero, the kinematic reference is kept and ``info['optimised']``
    says so."""
    from coopmpc.solvers import make_backend

    settings, system = ctx.settings, ctx.system
    X, U = kinematic.X, kinematic.U
    # the obstacles where they are now, as the path was planned: one that moves is the NMPC's
    # to predict, and the guide's to replan for when it meets the reference (Guide._blocked_ahead)
    situation = replace(ctx.situation, obstacle_velocity=np.zeros_like(ctx.situation.obstacle_velocity))
    if centers is not None:
        situation = replace(situation, obstacle_center=np.asarray(centers, float))
    cs = ctx.state_set.with_limits(system, situation.limits)
    env = obstacle_env(situation.obstacle_center, situation.obstacle_shape)
    # the reference keeps inside what the controller will allow: the clearances and margins of the path
    situation = replace(situation, state_margin=guide_margin(ctx, cs, env, [x_start, ctx.x_goal]))
    config = replace(
        ctx.config,
        h=kinematic.h,
        intervals=len(X) - 1,
        rk_substeps=max(ctx.config.rk_substeps, int(np.ceil(kinematic.h / 0.125))),
        barrier=False,
        terminal_alpha=None,
        soft=True,
        parametric=True,
    )
    t0 = time.perf_counter()
    ocp = OptimalControlProblem(system, config, situation, ctx.obstacle_names, ctx.state_set)
    ocp.set_reference(X, U)
    options = {"compile": False, "ipopt.max_iter": 500}
    backend = make_backend("ipopt", ocp, options, settings.optimise_time_limit)
    build = time.perf_counter() - t0
    sol = backend.solve(x_start, ocp.layout.pack(X, U), None)
    info = {
        **kinematic.info,
        "optimise_time": build + sol.solve_time,
        "optimiser_status": sol.status,
        "optimised": bool(sol.success),
        "max_slack": float(sol.max_slack),
    }
    if sol.success:
        X, U = ocp.layout.unpack(sol.w)
    return replace(kinematic, X=X, U=U, info=info)


def _planning_child(conn, ctx: GuideContext, x: np.ndarray, centers: np.ndarray | None) -> None:
    """In a forked process: plan and send the reference (or why not) back, each answer with the
    process's CPU time then (it starts at zero with the fork), then leave at once."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        kinematic = kinematic_reference(ctx, plan_path(ctx, x, centers), x)
        # at once: a guide to follow while it is optimised
        conn.send(("kinematic", kinematic, time.process_time()))
        conn.send(("ok", optimise_reference(ctx, kinematic, x, centers), time.process_time()))
    except NoPathError as e:
        conn.send(("no path", str(e), time.process_time()))
    except Exception as e:  # noqa: BLE001 - any failure goes back as a message
        conn.send(("failed", f"{type(e).__name__}: {e}", time.process_time()))
    conn.close()
    os._exit(0)


class PlanningJob:
    """Path and reference from a state (:func:`plan_path`, :func:`kinematic_reference`,
    :func:`optimise_reference`) in a forked process, which sends two answers: the kinematic
    reference as soon as the path is found, then the optimised one. The loop goes on while it
    runs, and every query starts from OMPL's state as it was before any planning in this
    process, seeded by ``settings.seed``: a path depends on its query alone, not on the
    queries before it."""

    def __init__(self, ctx: GuideContext, x: np.ndarray, centers: np.ndarray | None = None) -> None:
        fork = multiprocessing.get_context("fork")
        self.conn, child = fork.Pipe(duplex=False)
        self.process = fork.Process(target=_planning_child, args=(child, ctx, x.copy(), centers), daemon=True)
        self.process.start()
        self.started = time.perf_counter()
        child.close()
        self.done = False  # the last answer has come

    def receive(self, wait: float = 0.0) -> tuple[str, Any, float] | None:
        """The next answer, ``(status, value, cpu)`` with status ``kinematic``, ``ok`` (the
        optimised reference), ``no path`` or ``failed`` (a message), and the planning's CPU
        time when it was sent [s]; None if none came within ``wait`` s."""
        if self.done or not self.conn.poll(wait):
            return None
        try:
            status, value, cpu = self.conn.recv()
        except EOFError:
            status, value, cpu = "failed", "the planning process ended without an answer", self.cpu_time()
        self.done = status != "kinematic"
        return status, value, cpu

    def cpu_time(self) -> float:
        """The planning process's CPU time so far [s]: what planning on a core of its own would
        have taken, whatever else shares the machine (from ``/proc``; where there is none, the
        wall time since it started)."""
        try:
            fields = Path(f"/proc/{self.process.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
        except (OSError, ValueError, IndexError):
            return time.perf_counter() - self.started

    def result(self) -> Reference:
        """The optimised reference (waits for it); :class:`NoPathError` when no way was found."""
        while True:
            status, value, _ = self.receive(wait=None)
            if status != "kinematic":
                break
        self.cancel()
        if status == "no path":
            raise NoPathError(value)
        if status != "ok":
            raise RuntimeError(f"planning failed: {value}")
        return value

    def cancel(self) -> None:
        """End the process (done, or no longer wanted)."""
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(timeout=1.0)
        self.conn.close()


def planned(ctx: GuideContext, x: np.ndarray) -> Reference:
    """The reference from the state x, planned in a :class:`PlanningJob` (raises :class:`NoPathError`)."""
    job = PlanningJob(ctx, x)
    try:
        return job.result()
    finally:  # interrupted while waiting: the process goes too
        job.cancel()


class Guide:
    """Tracks a reference at every sample and replans when progress stalls (see the module doc).

    ``update(x)`` before each solve: takes a finished replan, moves the reference's clock
    ``tau`` (at most one sample per sample, slower when the team lags by more than 0.2 m,
    stopped at 0.4 m), asks for a new guide when needed and sets the OCP's reference window.
    ``events`` lists the replans (sample time asked, why, when taken, planning figures).

    ``paced``: in a simulation, a replan is taken no earlier in simulated time than its planning
    took in CPU time, and the simulation waits while the planning has used less: the loop sees
    the replan when a controller running in real time, its planner on a core of its own, would,
    whatever else shares the machine (the simulator sets it). In a loop of your own, which runs
    in real time, leave it off: a replan is taken once it is ready.
    """

    LAG = 0.2  # m of lag at which the reference's clock starts waiting for the team
    AHEAD = 5.0  # s of the reference checked against the obstacles where they are (or go)
    CHECK_EVERY = 5  # samples between those checks

    def __init__(
        self, ctx: GuideContext, ocp: OptimalControlProblem, reference: Reference, paced: bool = False
    ) -> None:
        self.ctx, self.ocp, self.reference = ctx, ocp, reference
        self.paced = paced
        self.settings = ctx.settings
        self.h = ocp.h
        self.k = 0  # samples so far
        self.tau = 0.0
        self.progress: list[float] = []  # per sample: the reference time nearest the team
        self.since = 0  # the sample the reference in force was taken at
        self.events: list[dict[str, Any]] = []
        self.references: list[Reference] = [reference]
        self._job: tuple[PlanningJob, int, float] | None = None  # the job, its sample, its wall start
        # answers come, not yet due: (wall s since the ask, status, value, planning CPU s)
        self._inbox: list[tuple[float, str, Any, float]] = []
        self.taken_at = [0.0]  # simulated time each reference was taken at
        self._planned_centers = ocp.situation.obstacle_center.copy()
        pairs = collision_pairs(ctx.system.n_agents, len(ctx.obstacle_names))  # the first rows of X
        self._obstacle_rows = {  # row -> obstacle name
            i: ctx.obstacle_names[z] for i, (_, _, _, z) in enumerate(pairs) if z is not None
        }

    def update(self, x: np.ndarray) -> float:
        """Set the OCP's reference for the measured state x; returns the reference time tau."""
        h = self.h
        self._collect(x)
        ref = self.reference
        xy = np.array([x[ref.ix], x[ref.iy]])
        lag = float(np.linalg.norm(ref.position(self.tau) - xy))
        self.tau += h * float(np.clip(2.0 - lag / self.LAG, 0.0, 1.0))
        near = ref.nearest_time(xy, max(0.0, self.tau - 5.0), self.tau + h, h / 2)
        self.progress.append(near)
        reason = self._why_replan(lag, near)
        if reason is not None:
            self._start(x, reason)
        self.ocp.set_reference(*ref.window(self.tau, self.ocp.N, h))
        self.k += 1
        return self.tau

    def _why_replan(self, lag: float, near: float) -> str | None:
        s = self.settings
        if s.replan_after <= 0 or self._job is not None or self.tau >= self.reference.duration:
            return None
        blocked = self._blocked_ahead()
        if blocked is not None:
            return blocked
        window = int(round(s.replan_after / self.h))
        if self.k - self.since < window:
            return None
        if lag > s.deviation:
            return f"left the reference by {lag:.2f} m"
        moved = near - self.progress[-1 - window]
        if moved < 0.25 * s.replan_after:
            return f"stalled: {moved:.1f} s of the reference gained in the last {s.replan_after:g} s"
        return None

    def _blocked_ahead(self) -> str | None:
        """Whether an obstacle that moved (or moves) meets the reference in the next AHEAD s:
        the reference's states against the obstacles where they will be then, unshrunk bounds."""
        s = self.ocp.situation
        moving = np.any(s.obstacle_velocity != 0) or not np.array_equal(
            s.obstacle_center, self._planned_centers
        )
        if not moving or self.k % self.CHECK_EVERY:
            return None
        cs = self.ocp.current_state_set
        ref = self.reference
        for dt in np.arange(0.0, self.AHEAD + 1e-9, ref.h):
            env = obstacle_env(s.obstacle_center + dt * s.obstacle_velocity, s.obstacle_shape)
            g = cs(ref.state(self.tau + dt), env)
            hit = [i for i in self._obstacle_rows if g[i] < cs.lower[i]]
            if hit:
                name = self._obstacle_rows[hit[0]]
                return f"{name} moved onto the reference {dt:.1f} s ahead"
        return None

    def _start(self, x: np.ndarray, reason: str) -> None:
        centers = self.ocp.situation.obstacle_center.copy()
        self._planned_centers = centers
        self._job = (PlanningJob(self.ctx, x, centers), self.k, time.perf_counter())
        self.events.append({"t_asked": self.k * self.h, "reason": reason})

    def _answers(self) -> list[tuple[float, str, Any, float]]:
        """The answers of the replan in flight to act on now (see ``paced``), in order."""
        job, k0, wall0 = self._job
        simulated = (self.k - k0) * self.h
        while not job.done:
            answer = job.receive()
            if answer is not None:
                self._inbox.append((time.perf_counter() - wall0, *answer))
                continue
            if not self.paced or job.cpu_time() >= simulated:
                break
            job.conn.poll(0.01)  # the planning has used less than the simulated time: wait for it
        due = [a for a in self._inbox if not self.paced or a[3] <= simulated]
        self._inbox = self._inbox[len(due) :]
        return due

    def _collect(self, x: np.ndarray) -> None:
        """Take what a replan has sent: the kinematic reference at once, the optimised one when it
        comes, each from the team's position now."""
        if self._job is None:
            return
        job, k0, _ = self._job
        event = self.events[-1]
        for wall, status, value, cpu in self._answers():
            t = self.k * self.h
            if status in ("kinematic", "ok"):
                self._take(value, x, (self.k - k0) * self.h)
                key = "kinematic" if status == "kinematic" else "optimised"
                event.update({f"t_{key}": t, f"wall_{key}": wall, f"cpu_{key}": cpu, "taken": True})
                if status == "ok":
                    event.update({k: v for k, v in value.info.items() if k != "path"})
            else:
                event.update({"t_failed": t, "error": value})
                event.setdefault("taken", False)
                self.since = self.k  # try again after another replan_after
        if job.done and not self._inbox:
            job.cancel()
            self._job = None

    def _take(self, reference: Reference, x: np.ndarray, elapsed: float) -> None:
        """Track ``reference`` from now; its clock at its time nearest the team (planned
        ``elapsed`` s ago, from where the team was then)."""
        xy = np.array([x[reference.ix], x[reference.iy]])
        self.reference, self.since = reference, self.k
        self.references.append(reference)
        self.taken_at.append(self.k * self.h)
        self.tau = reference.nearest_time(xy, 0.0, elapsed + self.h, self.h / 2)

    def summary(self) -> dict[str, Any]:
        """For the result's meta: the settings, every reference taken and every replan asked."""
        m = self.ctx.system.m
        return {
            "settings": asdict(self.settings),
            "references": [
                {"t_taken": t, "h": r.h, "object_pose": r.X[:, :m].tolist(), **r.info}
                for t, r in zip(self.taken_at, self.references, strict=True)
            ],
            "replans": list(self.events),
        }

    def close(self) -> None:
        """Stop a replan in flight (at the end of a run, or when it is interrupted)."""
        if self._job is not None:
            self._job[0].cancel()
            self._job = None
            self._inbox = []
