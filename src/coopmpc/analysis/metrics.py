"""Metrics of a closed-loop result, audited at every recorded point (between samples too).

Collisions are judged with the *exact* signed distance between the bounding
ellipsoids (:func:`coopmpc.geometry.ellipsoid_signed_distance`), not with the
controller's conservative condition, so a reported clearance is in metres. Everything
is computed from the result file alone (it records the constraint values and bounds
at every point), from any working directory, without rebuilding the model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from coopmpc.constraints import COLLISION_KINDS, relative_margins
from coopmpc.geometry import ellipsoid_signed_distance
from coopmpc.result import Result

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
    softened: int
    max_slack: float
    first_failure: str | None
    solve_time_median: float
    solve_time_p95: float
    solve_time_max: float
    wall_time: float
    samples: int
    notes: list[str] = field(default_factory=list)
    #: medians of the controller's preparation (before the measurement; NaN if it prepares
    #: nothing) and of its feedback (from the measurement to the input: the latency)
    prep_time_median: float = float("nan")
    feedback_time_median: float = float("nan")
    #: the load estimator's relative mass error when the object is half way to its goal, and at
    #: the end (NaN: no estimator, or its mass not estimated)
    mass_estimate_error_half_way: float = float("nan")
    mass_estimate_error_final: float = float("nan")
    mass_estimate_final: float = float("nan")  # kg, and the plant's true mass
    mass_true: float = float("nan")
    #: the guide in one line (its first path and reference, the replans), None without a guide
    guide: str | None = None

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


def _pose_errors(result: Result) -> tuple[np.ndarray, np.ndarray]:
    """Position and largest angle error of the object against the goal in force at each point."""
    task = result.meta["task"]
    m = len(task)
    x_des = goal_at_points(result)[:, :m]
    err = result.x[:, :m] - x_des
    pos = [k for k, c in enumerate(task) if c in ("x", "y", "z")]
    rot = [k for k, c in enumerate(task) if c in ("phi", "theta", "psi")]
    if rot:
        err[:, rot] = (err[:, rot] + np.pi) % (2 * np.pi) - np.pi
    p_err = np.linalg.norm(err[:, pos], axis=1) if pos else np.zeros(len(err))
    a_err = np.max(np.abs(err[:, rot]), axis=1) if rot else np.zeros(len(err))
    return p_err, a_err


def goal_at_points(result: Result) -> np.ndarray:
    """x_des (K, nx) in force at every recorded point (the goal may change during a run)."""
    K, S = len(result.t), len(result.t_sample)
    if S == 0:
        return np.tile(np.asarray(result.meta["x_des"], float), (K, 1))
    record = int(result.meta.get("record_per_sample", 10))
    owner = np.clip((np.arange(K) - 1) // record, 0, S - 1)
    return result.x_des[owner]


def clearances(result: Result) -> dict[str, np.ndarray]:
    """Exact signed distance (m) of every constrained pair at every recorded point."""
    out = {}
    C, P = result.body_center, result.body_shape
    for name, a, b, z in result.meta["collision_pairs"]:
        if z is not None:
            cb, Pb = result.obstacle_center[:, z], result.obstacle_shape[:, z]
        else:
            cb, Pb = C[:, b], P[:, b]
        out[name] = ellipsoid_signed_distance(C[:, a], P[:, a], cb, Pb)
    return out


def first_failure(result: Result) -> str | None:
    """One line on the first sample that was not a plain success: when, what the solver said,
    the rows its plan relaxed and the constraints nearest their bounds then (from the
    result's ``diagnosis``), e.g. ``first fallback at t = 1.3 s: Infeasible_Problem_Detected;
    nearest: agent1 det(J J^T) (-2.1 %)``."""
    diagnosis = result.meta.get("diagnosis") or []
    if not diagnosis:
        return None
    d = diagnosis[0]
    status = str(d.get("status", "")).split("; softened")[0]
    line = f"first {d['kind']} at t = {d['t']:.1f} s: {status}"
    if d.get("relaxed"):
        line += "; relaxed: " + ", ".join(f"{n} ({100 * v:.2g} %)" for n, v in d["relaxed"][:2])
    if d.get("nearest"):
        line += "; nearest: " + ", ".join(f"{n} ({100 * v:.2g} %)" for n, v in d["nearest"][:2])
    if d.get("refused"):
        refused = d["refused"]
        line += f"; nearest along its stop: {refused['nearest']} ({100 * refused['margin']:.2g} %)"
    if d.get("brake"):
        rate, by = d["brake"]["rate"], d["brake"].get("by", "law" if d["brake"]["rate"] else "plan")
        line += {
            "law": f"; braked at {rate:g}/s",
            "ocp": "; braked by the braking OCP (no braking rate's stop kept every bound)",
            "plan": "; no stop stayed inside the bounds: applied the failed plan's first input",
        }[by]
    return line


def time_to_converge(
    result: Result, p_err: np.ndarray | None = None, a_err: np.ndarray | None = None
) -> float | None:
    """When the object entered its goal's tolerance (1 cm, 0.01 rad) for good (None: it is
    not inside at the end); the errors at each point when known (:func:`_pose_errors`)."""
    if p_err is None or a_err is None:
        p_err, a_err = _pose_errors(result)
    inside = (p_err <= POSITION_TOL) & (a_err <= ANGLE_TOL)
    if not len(inside) or not inside[-1]:
        return None
    outside = np.nonzero(~inside)[0]
    return float(result.t[outside[-1] + 1]) if len(outside) else float(result.t[0])


def _median(values: np.ndarray) -> float:
    """The median of the finite values (NaN if none)."""
    finite = values[np.isfinite(values)]
    return float(np.median(finite)) if len(finite) else float("nan")


def compute_metrics(result: Result) -> Metrics:
    """Audit a result: errors, convergence, clearances, singularity margins, bounds, solver."""
    meta = result.meta
    K = len(result.t)
    p_err, a_err = _pose_errors(result)
    t_conv = time_to_converge(result, p_err, a_err)
    converged = bool(result.complete and t_conv is not None)
    names, kinds = meta["constraint_names"], meta["constraint_kinds"]
    G, lower, upper = result.constraint, result.constraint_lower, result.constraint_upper
    bad = (G < lower) | (G > upper)
    collision = np.array([k in COLLISION_KINDS for k in kinds], bool)
    # collisions are audited exactly, not with the constraint function of the OCP
    bad[:, collision] = False
    clear = clearances(result) if K else {}
    violations = {name: int(np.sum(bad[:, k])) for k, name in enumerate(names) if bad[:, k].any()}
    exact_bad = np.zeros(K, bool)
    for name, d in clear.items():
        if np.any(d < 0):
            violations[f"collision {name}"] = int(np.sum(d < 0))
            exact_bad |= d < 0
    violation_points = int(np.sum(bad.any(axis=1) | exact_bad))
    agents = [n for n, kind in zip(meta["body_names"], meta["body_kinds"], strict=True) if kind == "agent"]
    names_q = meta["state_names"][2 * len(meta["task"]) :]
    u = result.u
    u_violations = int(np.sum((u < result.u_lower - 1e-9) | (u > result.u_upper + 1e-9))) if len(u) else 0
    tau = result.torque
    u_violations += int(np.sum((tau < result.torque_lower - 1e-9) | (tau > result.torque_upper + 1e-9)))
    st = result.solve_time
    notes = []
    if not result.complete:
        notes.append(f"run incomplete: {meta.get('status')}")
    elif K and not converged:  # why not: where it ended, how fast, what held it
        m_task = len(meta["task"])
        speed = float(np.linalg.norm(result.x[-1, m_task : 2 * m_task]))
        margins = relative_margins(G[-1], lower[-1], upper[-1])
        near = np.argsort(margins)[:2]
        notes.append(
            f"did not reach the goal: {p_err[-1]:.2f} m and {a_err[-1]:.2g} rad short at the end, "
            + ("at rest" if speed < 1e-3 else f"moving at {speed:.2g}")
            + "; nearest constraints then: "
            + ", ".join(f"{names[k]} ({100 * margins[k]:.2g} % of its bound)" for k in near)
        )
    return Metrics(
        complete=result.complete,
        status=str(meta.get("status")),
        final_position_error=float(p_err[-1]) if K else float("nan"),
        final_angle_error=float(a_err[-1]) if K else float("nan"),
        converged=converged,
        time_to_converge=t_conv,
        min_clearance={k: float(v.min()) for k, v in clear.items()},
        min_det_JJt={a: float(result.det_JJt[:, i].min()) for i, a in enumerate(agents)} if K else {},
        max_abs_u=float(np.abs(u).max()) if len(u) else 0.0,
        u_bound_violations=u_violations,
        max_abs_qdot={n: float(np.abs(result.qdot[:, k]).max()) for k, n in enumerate(names_q)} if K else {},
        violations=violations,
        violation_points=violation_points,
        max_grasp_residual=float(np.abs(result.grasp_residual).max()) if K else 0.0,
        fallbacks=int(np.sum(result.fallback)),
        softened=int(np.sum(result.softened)),
        max_slack=float(np.max(result.slack, initial=0.0)),
        first_failure=first_failure(result),
        solve_time_median=float(np.median(st)) if len(st) else float("nan"),
        solve_time_p95=float(np.percentile(st, 95)) if len(st) else float("nan"),
        solve_time_max=float(np.max(st)) if len(st) else float("nan"),
        prep_time_median=_median(result.prep_time),
        feedback_time_median=_median(result.feedback_time),
        wall_time=float(meta.get("wall_time", float("nan"))),
        samples=len(st),
        notes=notes,
        **_mass_estimate_errors(result),
        guide=_guide_summary(meta.get("guide")),
    )


def _guide_summary(guide: dict | None) -> str | None:
    """The guide's first path and reference, and its replans, in one line."""
    if not guide:
        return None
    first = guide["references"][0]
    line = (
        f"path {first['path_length']:.1f} m planned in {first['plan_time']:.1f} s ({first['planner']}), "
        f"reference {'optimised' if first['optimised'] else 'NOT optimised (kinematic)'} in "
        f"{first['optimise_time']:.1f} s"
    )
    replans = guide["replans"]
    taken = sum(bool(e.get("taken")) for e in replans)
    reasons = "; ".join(f"{e['t_asked']:.1f} s: {e['reason']}" for e in replans[:3])
    return line + f"; {len(replans)} replans asked, {taken} taken" + (f" ({reasons})" if replans else "")


def _mass_estimate_errors(result: Result) -> dict[str, float]:
    """The estimated mass's relative error at the first sample where the object has covered half
    its initial distance to the goal, and at the last sample."""
    names = result.meta.get("estimated_parameters", [])
    S = len(result.t_sample)
    if "mass" not in names or not S:
        return {}
    k = names.index("mass")
    truth = float(result.meta["true_parameters"][k])
    err = np.abs(result.estimate[:, k] - truth) / truth
    position = [i for i, c in enumerate(result.meta["task"]) if c in ("x", "y", "z")]
    distance = np.linalg.norm(result.x_measured[:, position] - result.x_des[:, position], axis=1)
    half = np.nonzero(distance <= 0.5 * distance[0])[0]
    return {
        "mass_estimate_error_half_way": float(err[half[0]]) if len(half) else float("nan"),
        "mass_estimate_error_final": float(err[-1]),
        "mass_estimate_final": float(result.estimate[-1, k]),
        "mass_true": truth,
    }


def metrics_rows(m: Metrics) -> list[tuple[str, str]]:
    """The metrics as (name, value) rows, the verdict last (the text table, the report)."""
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
        ("fallbacks (braked)", str(m.fallbacks)),
        ("softened samples", f"{m.softened} (max slack {100 * m.max_slack:.3g} % of a bound)"),
        (
            "solve time median / p95 / max",
            f"{1e3 * m.solve_time_median:.1f} / {1e3 * m.solve_time_p95:.1f} / "
            f"{1e3 * m.solve_time_max:.1f} ms",
        ),
        (
            (
                "preparation / feedback median",
                f"{1e3 * m.prep_time_median:.2f} / {1e3 * m.feedback_time_median:.2f} ms "
                "(before the measurement / from the measurement to the input)",
            )
            if np.isfinite(m.prep_time_median)
            else (
                "feedback median",
                f"{1e3 * m.feedback_time_median:.2f} ms (from the measurement to the input)",
            )
        ),
        ("samples, wall time", f"{m.samples}, {m.wall_time:.1f} s"),
        *(
            [
                (
                    "mass estimate (plant's)",
                    f"{m.mass_estimate_final:.4g} kg ({m.mass_true:.4g} kg): "
                    f"{100 * m.mass_estimate_error_half_way:.2g} % off half way, "
                    f"{100 * m.mass_estimate_error_final:.2g} % at the end",
                )
            ]
            if np.isfinite(m.mass_estimate_error_final)
            else []
        ),
        *([("guide", m.guide)] if m.guide else []),
        ("verdict", "OK" if m.ok else "NOT OK"),
    ]
    if m.first_failure:
        rows.insert(-1, ("first failure", m.first_failure))
    rows[-1:-1] = [("note", note) for note in m.notes if not note.startswith("run incomplete")]
    return rows


def format_metrics(m: Metrics) -> str:
    """A plain-text table of the metrics."""
    rows = metrics_rows(m)
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
