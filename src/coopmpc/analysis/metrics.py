"""Metrics of a closed-loop result, audited at every recorded point (between samples too).

Collisions are judged with the *exact* signed distance between the bounding
ellipsoids (:func:`coopmpc.geometry.ellipsoid_signed_distance`), not with the
controller's conservative condition, so a reported clearance is in metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from coopmpc.constraints import (
    COLLISION_KINDS,
    collision_pairs,
    input_constraints,
    pair_name,
)
from coopmpc.geometry import ellipsoid_signed_distance
from coopmpc.result import Result
from coopmpc.scenario import Scenario, parse_scenario

POSITION_TOL = 0.01  # m
ANGLE_TOL = 0.01  # rad
GRASP_TOL = 1e-3  # m, rad


@dataclass
class Metrics:
    """Everything a user needs to trust a run; see :func:`compute_metrics`."""

    complete: bool
    status: str
    final_position_error: float
    final_angle_error: float
    converged: bool
    time_to_converge: float | None
    min_clearance: dict[str, float]
    min_det_JJt: dict[str, float]
    max_abs_u: float
    u_bound_violations: int
    max_abs_qdot: dict[str, float]
    violations: dict[str, int]
    violation_points: int
    max_grasp_residual: float
    fallbacks: int
    solve_time_median: float
    solve_time_p95: float
    solve_time_max: float
    wall_time: float
    samples: int
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Complete, converged, no violation, no fallback, rigid grasp."""
        return (
            self.complete
            and self.converged
            and self.violation_points == 0
            and self.u_bound_violations == 0
            and self.fallbacks == 0
            and self.max_grasp_residual <= GRASP_TOL
        )

    def as_dict(self) -> dict:
        """Plain dictionary (JSON-ready)."""
        d = asdict(self)
        d["ok"] = self.ok
        return d


def scenario_of(result: Result) -> Scenario:
    """The scenario a result was computed from (as recorded in its meta)."""
    return parse_scenario(result.meta["scenario"], "recorded in the result")


def _pose_errors(result: Result, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    task = scenario.task
    x_O = result.x[:, : len(task)]
    err = x_O - np.asarray(scenario.object_pose_des)
    pos = [k for k, c in enumerate(task) if c in ("x", "y", "z")]
    rot = [k for k, c in enumerate(task) if c in ("phi", "theta", "psi")]
    if rot:
        err[:, rot] = (err[:, rot] + np.pi) % (2 * np.pi) - np.pi
    p_err = np.linalg.norm(err[:, pos], axis=1) if pos else np.zeros(len(x_O))
    a_err = np.max(np.abs(err[:, rot]), axis=1) if rot else np.zeros(len(x_O))
    return p_err, a_err


def clearances(result: Result, scenario: Scenario) -> dict[str, np.ndarray]:
    """Exact signed distance (m) of every constrained pair at every recorded point."""
    out = {}
    C, P = result.body_center, result.body_shape
    for pair in collision_pairs(scenario):
        _, a, b, z = pair
        if z is not None:
            cb = np.broadcast_to(result.obstacle_center[z], C[:, a].shape)
            Pb = np.broadcast_to(result.obstacle_shape[z], P[:, a].shape)
        else:
            cb, Pb = C[:, b], P[:, b]
        out[pair_name(scenario, pair)] = ellipsoid_signed_distance(C[:, a], P[:, a], cb, Pb)
    return out


def compute_metrics(result: Result, scenario: Scenario | None = None) -> Metrics:
    """Audit a result: errors, convergence, clearances, singularity margins, bounds, solver."""
    scenario = scenario or scenario_of(result)
    system = scenario.system
    K = len(result.t)
    p_err, a_err = _pose_errors(result, scenario)
    inside = (p_err <= POSITION_TOL) & (a_err <= ANGLE_TOL)
    converged = bool(result.complete and K and inside[-1])
    t_conv = None
    if K and inside[-1]:
        outside = np.nonzero(~inside)[0]
        t_conv = float(result.t[outside[-1] + 1]) if len(outside) else float(result.t[0])
    cs = scenario.state_set
    G = np.array(cs.function.map(K)(result.x.T)).T if K else np.zeros((0, len(cs.names)))
    bad = (G < cs.lower) | (G > cs.upper)
    collision = np.array([k in COLLISION_KINDS for k in cs.kinds])
    # collisions are audited exactly, not with the conservative condition
    bad[:, collision] = False
    clear = clearances(result, scenario) if K else {}
    violations = {name: int(np.sum(bad[:, k])) for k, name in enumerate(cs.names) if bad[:, k].any()}
    exact_bad = np.zeros(K, bool)
    for name, d in clear.items():
        if np.any(d < 0):
            violations[f"collision {name}"] = int(np.sum(d < 0))
            exact_bad |= d < 0
    violation_points = int(np.sum(bad.any(axis=1) | exact_bad))
    det = np.array(system.manipulability.map(K)(result.q.T)).T if K else np.zeros((0, system.n_agents))
    qdot = np.array(system.qdot.map(K)(result.x.T)).T if K else np.zeros((0, system.nq))
    names_q = system.state_names[2 * system.m :]
    u_max = np.concatenate([a.bounds.u_max for a in scenario.agents])
    u = result.u
    torque_violations = 0
    _, _, torque_set = input_constraints(scenario, system)
    if torque_set is not None and len(u):
        record = int(result.meta.get("record_per_sample", 10))
        x_at_samples = result.x[: len(u) * record : record]
        tau = np.array(torque_set.function.map(len(u))(x_at_samples.T, u.T)).T
        torque_violations = int(np.sum((tau < torque_set.lower - 1e-9) | (tau > torque_set.upper + 1e-9)))
        u_max = np.full_like(u_max, np.inf)  # the box does not apply; the torques are bounded instead
    res = np.array(system.grasp_residual.map(K)(result.x.T)).T if K else np.zeros((0, 1))
    st = result.solve_time
    notes = []
    if not result.complete:
        notes.append(f"run incomplete: {result.meta.get('status')}")
    return Metrics(
        complete=result.complete,
        status=str(result.meta.get("status")),
        final_position_error=float(p_err[-1]) if K else float("nan"),
        final_angle_error=float(a_err[-1]) if K else float("nan"),
        converged=converged,
        time_to_converge=t_conv,
        min_clearance={k: float(v.min()) for k, v in clear.items()},
        min_det_JJt={a.name: float(det[:, i].min()) for i, a in enumerate(scenario.agents)} if K else {},
        max_abs_u=float(np.abs(u).max()) if len(u) else 0.0,
        u_bound_violations=(int(np.sum(np.abs(u) > u_max + 1e-9)) if len(u) else 0) + torque_violations,
        max_abs_qdot={n: float(np.abs(qdot[:, k]).max()) for k, n in enumerate(names_q)} if K else {},
        violations=violations,
        violation_points=violation_points,
        max_grasp_residual=float(np.abs(res).max()) if K else 0.0,
        fallbacks=int(np.sum(result.fallback)),
        solve_time_median=float(np.median(st)) if len(st) else float("nan"),
        solve_time_p95=float(np.percentile(st, 95)) if len(st) else float("nan"),
        solve_time_max=float(np.max(st)) if len(st) else float("nan"),
        wall_time=float(result.meta.get("wall_time", float("nan"))),
        samples=len(st),
        notes=notes,
    )


def format_metrics(m: Metrics) -> str:
    """A plain-text table of the metrics."""
    rows = [
        ("run", "complete" if m.complete else f"INCOMPLETE ({m.status})"),
        ("final position error", f"{m.final_position_error:.4g} m"),
        ("final angle error", f"{m.final_angle_error:.4g} rad"),
        ("converged (1 cm, 0.01 rad)", f"yes, at t = {m.time_to_converge:.1f} s" if m.converged else "NO"),
    ]
    rows += [(f"min clearance {k}", f"{v:.4g} m") for k, v in m.min_clearance.items()]
    rows += [(f"min det(J J^T) {k}", f"{v:.4g}") for k, v in m.min_det_JJt.items()]
    rows += [
        ("max |u|", f"{m.max_abs_u:.4g} ({m.u_bound_violations} samples beyond the bound)"),
        (
            "max |qdot|",
            ", ".join(f"{k.split('.')[-1]} {v:.3g}" for k, v in list(m.max_abs_qdot.items())[:4])
            + (" ..." if len(m.max_abs_qdot) > 4 else ""),
        ),
        (
            "constraint violations",
            f"{m.violation_points} recorded points"
            + (": " + ", ".join(f"{k} x{v}" for k, v in m.violations.items()) if m.violations else ""),
        ),
        ("max grasp residual", f"{m.max_grasp_residual:.3g}"),
        ("fallbacks", str(m.fallbacks)),
        (
            "solve time median / p95 / max",
            f"{1e3 * m.solve_time_median:.1f} / {1e3 * m.solve_time_p95:.1f} / "
            f"{1e3 * m.solve_time_max:.1f} ms",
        ),
        ("samples, wall time", f"{m.samples}, {m.wall_time:.1f} s"),
        ("verdict", "OK" if m.ok else "NOT OK"),
    ]
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
