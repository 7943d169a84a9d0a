"""Plots of a result as PNG files: the figures of the paper's simulation section and more.

- ``object_errors.png``: x_O - x_O,des (paper's Fig. "errors of the object");
- ``object_velocities.png``: v_O (Fig. "velocities of the object");
- ``<agent>_errors.png``: each vehicle's and arm's joint errors q_i - q_i,des;
- ``<agent>_inputs.png``: each agent's inputs u_i with their bounds;
- ``clearance.png``: exact clearance of every constrained pair, with the zero line
  (the six tightest named with their minimum, the others grey);
- ``paths_top.png``: a top-down view of the paths, obstacles and bodies;
- ``paths_side.png``: the same seen from the side (x-z), when the task has z;
- ``estimates.png``: the load estimator's estimates against the plant's truth, when the
  controller estimated the load.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from coopmpc.analysis.metrics import clearances, goal_at_points  # noqa: E402
from coopmpc.result import Result  # noqa: E402
from coopmpc.system import selection_matrix  # noqa: E402

UNITS = {
    "x": "m",
    "y": "m",
    "z": "m",
    "phi": "rad",
    "theta": "rad",
    "psi": "rad",
    "vx": "m/s",
    "vy": "m/s",
    "vz": "m/s",
    "wx": "rad/s",
    "wy": "rad/s",
    "wz": "rad/s",
}


def _coordinate_unit(name: str) -> str:
    coord = name.split(".")[-1]
    if coord in UNITS:
        return UNITS[coord]
    return "m" if coord.startswith("base_") and coord[5:] in ("x", "y", "z") else "rad"


def _time_series(ax, t, Y, names, ylabel, title):
    for k, name in enumerate(names):
        ax.plot(t, Y[:, k], label=name)
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, ncol=2)


CLEARANCE_PAIRS_NAMED = 6  # clearance.png: how many of the tightest pairs get a colour and a name


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _wrap(err: np.ndarray, angular: list[bool]) -> np.ndarray:
    err = err.copy()
    for k, ang in enumerate(angular):
        if ang:
            err[:, k] = (err[:, k] + np.pi) % (2 * np.pi) - np.pi
    return err


VIEWS = {"top": (0, 1), "side": (0, 2)}  # world axes drawn by each view (x-y, x-z)


def _ellipse_shadow(center: np.ndarray, shape: np.ndarray, dims: tuple[int, int], **kw) -> Ellipse:
    """The shadow of an ellipsoid on a coordinate plane: E(c, Q) projects to E(c_dims, Q_dims)."""
    Q = np.linalg.inv(shape)[np.ix_(dims, dims)]
    w, V = np.linalg.eigh(Q)
    angle = np.degrees(np.arctan2(V[1, 1], V[0, 1]))
    return Ellipse(center[list(dims)], 2 * np.sqrt(w[1]), 2 * np.sqrt(w[0]), angle=angle, **kw)


def _agent_slices(result: Result) -> list[tuple[str, slice]]:
    """(name, slice of q) of every agent, from the result's layout."""
    out, start = [], 0
    for name, joints in result.meta["q_layout"].items():
        out.append((name, slice(start, start + len(joints))))
        start += len(joints)
    return out


def plot_result(result: Result, out_dir: str | Path) -> list[Path]:
    """Write every plot of a result into out_dir; returns the paths (the result file alone suffices)."""
    meta = result.meta
    task = meta["task"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t, X = result.t, result.x
    m = len(task)
    names = meta["state_names"]
    x_des = goal_at_points(result)
    rot = [c in ("phi", "theta", "psi") for c in task]
    paths = []
    title_run = f"{meta['name']}" + ("" if result.complete else " (INCOMPLETE run)")

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    err = _wrap(X[:, :m] - x_des[:, :m], rot)
    pos = [k for k, r in enumerate(rot) if not r]
    ang = [k for k, r in enumerate(rot) if r]
    _time_series(
        axes[0],
        t,
        err[:, pos],
        [f"{task[k]} error" for k in pos],
        "position error [m]",
        f"{title_run}: object pose error x_O - x_O,des",
    )
    if ang:
        _time_series(axes[1], t, err[:, ang], [f"{task[k]} error" for k in ang], "angle error [rad]", "")
    else:
        axes[1].set_visible(False)
    paths.append(_save(fig, out / "object_errors.png"))

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    vn = names[m : 2 * m]
    _time_series(
        axes[0],
        t,
        X[:, m : 2 * m][:, pos],
        [vn[k].split(".")[-1] for k in pos],
        "velocity [m/s]",
        f"{title_run}: object velocity v_O",
    )
    if ang:
        _time_series(
            axes[1],
            t,
            X[:, m : 2 * m][:, ang],
            [vn[k].split(".")[-1] for k in ang],
            "angular velocity [rad/s]",
            "",
        )
    else:
        axes[1].set_visible(False)
    paths.append(_save(fig, out / "object_velocities.png"))

    u_names = meta["input_names"]
    ts = result.t_sample
    for i, (agent, sl) in enumerate(_agent_slices(result)):
        qn = [n.split(".")[-1] for n in names[2 * m :][sl]]
        e = X[:, 2 * m :][:, sl] - x_des[:, 2 * m :][:, sl]
        base = [k for k, n in enumerate(qn) if n.startswith("base_")]
        arm = [k for k, n in enumerate(qn) if not n.startswith("base_")]
        fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        _time_series(
            axes[0],
            t,
            e[:, base],
            [f"{qn[k]} error" for k in base],
            "vehicle error [m or rad]",
            f"{title_run}: {agent} vehicle errors q - q_des",
        )
        _time_series(
            axes[1],
            t,
            e[:, arm],
            [f"{qn[k]} error" for k in arm],
            "arm joint error [rad]",
            f"{agent} arm errors",
        )
        paths.append(_save(fig, out / f"{agent}_errors.png"))

        fig, ax = plt.subplots(figsize=(8, 4.5))
        cols = slice(i * m, (i + 1) * m)
        u_max = result.u_upper[:, cols]
        u_max = u_max[np.isfinite(u_max)]
        for k, name in enumerate(u_names[cols]):
            if len(ts):
                ax.step(
                    np.append(ts, ts[-1] + meta["h"]),
                    np.append(result.u[:, cols][:, k], result.u[-1, cols][k]),
                    where="post",
                    label=name.split(".")[-1],
                )
        for b in np.unique(u_max):
            ax.axhline(b, color="r", ls="--", lw=1)
            ax.axhline(-b, color="r", ls="--", lw=1)
        ax.plot([], [], "r--", lw=1, label="bound")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("force [N] / moment [N m]")
        ax.set_title(f"{title_run}: {agent} inputs u (end-effector wrench)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8, ncol=3)
        paths.append(_save(fig, out / f"{agent}_inputs.png"))

    clear = clearances(result)
    if clear:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        # the tightest pairs in colour, named with their minimum; the others in grey
        order = sorted(clear, key=lambda name: float(np.min(clear[name])))
        for k, name in enumerate(order):
            d = clear[name]
            if k < CLEARANCE_PAIRS_NAMED:
                ax.plot(t, d, label=f"{name} (min {np.min(d):.3f} m)", zorder=3)
            else:
                ax.plot(t, d, color="0.75", lw=0.8, zorder=2)
        if len(order) > CLEARANCE_PAIRS_NAMED:
            ax.plot([], [], color="0.75", lw=0.8, label=f"{len(order) - CLEARANCE_PAIRS_NAMED} other pairs")
        ax.axhline(0.0, color="k", ls="--", lw=1, label="contact (0 m)")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("clearance [m]")
        ax.set_title(f"{title_run}: exact clearance between bounding ellipsoids")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
        paths.append(_save(fig, out / "clearance.png"))

    paths.append(plot_paths(result, out / "paths_top.png"))
    if "z" in task:
        paths.append(plot_paths(result, out / "paths_side.png", view="side"))
    if result.meta.get("estimated_parameters"):
        paths.append(plot_estimates(result, out / "estimates.png", title_run))
    return paths


WRENCH_COLUMNS = ("wrench_fx", "wrench_fy", "wrench_fz", "wrench_mx", "wrench_my", "wrench_mz")


def plot_estimates(result: Result, path: str | Path, title_run: str = "") -> Path:
    """The load estimator's estimates with a band of two standard deviations, against the
    plant's true values (dashed): the mass, the centre of mass, the external wrench (the
    plant's push over time)."""
    names = result.meta["estimated_parameters"]
    truth = np.asarray(result.meta["true_parameters"], float)
    t, est, std = result.t_sample, result.estimate, result.estimate_std
    groups = [
        (g, [k for k, n in enumerate(names) if n.startswith(g)], unit)
        for g, unit in (("mass", "kg"), ("com", "m"), ("wrench", "N / N m"))
    ]
    groups = [g for g in groups if g[1]]
    fig, axes = plt.subplots(len(groups), 1, figsize=(8, 2.8 * len(groups)), sharex=True, squeeze=False)
    for ax, (group, columns, unit) in zip(axes[:, 0], groups, strict=True):
        for k in columns:
            (line,) = ax.plot(t, est[:, k], label=f"{names[k]} estimate")
            band = (est[:, k] - 2 * std[:, k], est[:, k] + 2 * std[:, k])
            ax.fill_between(t, *band, color=line.get_color(), alpha=0.15)
            true = (
                result.disturbance[:, WRENCH_COLUMNS.index(names[k])]
                if group == "wrench"
                else np.full(len(t), truth[k])
            )
            ax.plot(t, true, "--", color=line.get_color(), lw=1.2, label=f"{names[k]} true (plant)")
        ax.set_ylabel(f"{group} [{unit}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    axes[0, 0].set_title(f"{title_run}: load estimates (band: 2 standard deviations) against the plant")
    axes[-1, 0].set_xlabel("time t [s]")
    return _save(fig, Path(path))


def _draw_guide(ax, guide: dict | None, S: np.ndarray, dims: tuple[int, int], view: str) -> None:
    """A guided run's planned paths (top view) and references (object positions every interval),
    one colour per path; a replan's kinematic and optimised references share theirs."""
    if not guide:
        return
    colors = ["tab:purple", "tab:pink", "tab:brown", "tab:olive", "tab:cyan"]
    previous, c = None, -1
    for j, ref in enumerate(guide["references"]):
        when = "" if j == 0 else f" (replan, from {ref['t_taken']:.1f} s)"
        xy = np.asarray(ref["path"])
        if previous is None or not np.array_equal(xy, previous):
            c += 1
            if view == "top":
                ax.plot(
                    xy[:, 0],
                    xy[:, 1],
                    color=colors[c % len(colors)],
                    ls=":",
                    lw=1.5,
                    label=f"planned path{when}",
                )
        previous = xy
        p = (np.asarray(ref["object_pose"]) @ S)[:, :3]
        kind = "" if ref["optimised"] else ", kinematic"
        ax.plot(
            p[:, dims[0]], p[:, dims[1]], "." if ref["optimised"] else "x", color=colors[c % len(colors)],
            ms=4, label=f"reference every {ref['h']:g} s{kind}{when}",
        )  # fmt: skip


def plot_paths(result: Result, path: str | Path, snapshots: int = 7, view: str = "top") -> Path:
    """Top-down (x-y) or side (x-z) view: object and body paths, obstacles, bodies at a few instants.

    Obstacles are drawn where they were at the start; one that moves also where it ended, and its path.
    A guided run adds the planned path and the reference (:func:`_draw_guide`).
    """
    meta = result.meta
    agents = [n for n, kind in zip(meta["body_names"], meta["body_kinds"], strict=True) if kind == "agent"]
    n_bodies = len(meta["body_names"])
    dims = VIEWS[view]
    fig, ax = plt.subplots(figsize=(7.5, 7.5) if view == "top" else (9.0, 5.0))
    for z, _obs in enumerate(meta["obstacle_names"]):
        track = result.obstacle_center[:, z]
        if len(track) and np.ptp(track, axis=0).max() > 0:
            ax.add_patch(
                _ellipse_shadow(track[-1], result.obstacle_shape[-1, z], dims, color="0.3", alpha=0.25)
            )
            ax.plot(track[:, dims[0]], track[:, dims[1]], color="0.3", ls=":", lw=1)
        ax.add_patch(
            _ellipse_shadow(
                result.obstacle_center[0, z],
                result.obstacle_shape[0, z],
                dims,
                color="0.3",
                alpha=0.5,
                label="obstacle" if z == 0 else None,
            )
        )
    K = len(result.t)
    p_O = result.object_pose[:, :3]  # object position (the result holds the full 6-D pose)
    # snapshots evenly spaced along the object's path (not in time: it rests at the goal)
    step = np.linalg.norm(np.diff(p_O, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    idx = np.unique(np.searchsorted(arc, np.linspace(0, arc[-1], snapshots)).clip(0, K - 1)) if K else []
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k in idx:
        for b in range(n_bodies):
            is_obj = b == len(agents)
            ax.add_patch(
                _ellipse_shadow(
                    result.body_center[k, b],
                    result.body_shape[k, b],
                    dims,
                    fill=False,
                    ec="k" if is_obj else colors[b % len(colors)],
                    lw=0.8,
                    alpha=0.6,
                    ls="-" if is_obj else "--",
                )
            )
        ax.annotate(
            f"{result.t[k]:.0f} s",
            p_O[k, list(dims)],
            fontsize=7,
            xytext=(4, 4),
            textcoords="offset points",
        )
    ax.plot(p_O[:, dims[0]], p_O[:, dims[1]], "k-", lw=2, label="object")
    for i, agent in enumerate(agents):
        c = result.body_center[:, i]
        ax.plot(c[:, dims[0]], c[:, dims[1]], color=colors[i % len(colors)], label=f"{agent} (body dashed)")
    m = len(meta["task"])
    S = selection_matrix(tuple(meta["task"]))
    _draw_guide(ax, meta.get("guide"), S, dims, view)
    goal = (goal_at_points(result)[-1, :m] @ S)[:3] if len(result.t) else np.zeros(3)
    ax.plot(goal[dims[0]], goal[dims[1]], "g*", ms=14, label="goal")
    ax.plot(p_O[0, dims[0]], p_O[0, dims[1]], "ko", label="start")
    ax.set_aspect("equal")
    ax.autoscale_view()
    labels = "xyz"
    ax.set_xlabel(f"{labels[dims[0]]} [m]")
    ax.set_ylabel(f"{labels[dims[1]]} [m]")
    what = "top-down view" if view == "top" else "side view"
    ax.set_title(f"{meta['name']}: {what}, paths of the body centres (bodies at {len(idx)} instants)")
    ax.grid(True, alpha=0.3)
    if view == "top":
        ax.legend(loc="best", fontsize=8)
    else:  # a wide, short view: the legend beside it, not over the paths or the title
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return _save(fig, Path(path))


#: Colours of a campaign's verdicts (``coopmpc.campaign.VERDICTS``).
VERDICT_COLOURS = {
    "reached": "tab:green",
    "not reached": "tab:orange",
    "invalid": "0.6",
    "crashed": "tab:red",
    "timeout": "tab:purple",
    "lost": "black",
}


def _numeric(rows: list[dict], column: str) -> np.ndarray:
    values = []
    for r in rows:
        v = r.get(column)
        values.append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan)
    return np.array(values)


def swept_columns(rows: list[dict], axes: list[str]) -> list[str]:
    """The drawn-value columns that vary between the cases, each distinct series once (a radius
    drawn for all three semi-axes alike is one column, a constant entry none)."""
    series = {c: [repr(r.get(c)) for r in rows] for c in axes}
    varying = [c for c in axes if len(set(series[c])) > 1]
    return [c for k, c in enumerate(varying) if all(series[c] != series[o] for o in varying[:k])]


def plot_campaign(rows: list[dict], axes: list[str], path: str | Path, bins: int = 5) -> Path:
    """``outcome.png`` of a campaign: each case over the first two swept values (coloured by
    verdict), and per swept value the final position error of each case with the success
    rate over ``bins`` quantile bins of that value."""
    columns = [c for c in swept_columns(rows, axes) if np.isfinite(_numeric(rows, c)).any()][:6]
    panels = (1 if len(columns) >= 2 else 0) + len(columns) or 1
    cols = min(panels, 3)
    fig, grid = plt.subplots(
        (panels + cols - 1) // cols,
        cols,
        figsize=(5.2 * cols, 4.2 * ((panels + cols - 1) // cols)),
        squeeze=False,
    )
    cells = list(grid.flat)
    verdicts = np.array([r["verdict"] for r in rows])
    shown = [v for v in VERDICT_COLOURS if (verdicts == v).any()]
    k = 0
    if len(columns) >= 2:
        ax = cells[0]
        a, b = _numeric(rows, columns[0]), _numeric(rows, columns[1])
        for v in shown:
            sel = verdicts == v
            ax.scatter(a[sel], b[sel], s=18, c=VERDICT_COLOURS[v], label=f"{v} ({sel.sum()})")
        ax.set_xlabel(columns[0])
        ax.set_ylabel(columns[1])
        ax.set_title("every case, by verdict")
        ax.legend(fontsize=8)
        ax.grid(True, alpha=0.3)
        k = 1
    error = np.maximum(_numeric(rows, "final_position_error"), 1e-12)
    reached = np.array([bool(r.get("reached")) for r in rows])
    for column in columns:
        ax = cells[k]
        k += 1
        value = _numeric(rows, column)
        for v in shown:
            sel = (verdicts == v) & np.isfinite(error)
            ax.scatter(value[sel], error[sel], s=14, c=VERDICT_COLOURS[v], label=v)
        ax.set_yscale("log")
        ax.axhline(0.01, color="0.5", ls="--", lw=0.8)
        ax.set_xlabel(column)
        ax.set_ylabel("final position error [m] (dashed: 1 cm)")
        ax.grid(True, alpha=0.3)
        finite = np.isfinite(value)
        if finite.sum() >= 2 * bins:
            edges = np.unique(np.quantile(value[finite], np.linspace(0, 1, bins + 1)))
            which = np.clip(np.searchsorted(edges, value[finite], side="right") - 1, 0, len(edges) - 2)
            rate = [reached[finite][which == i].mean() for i in range(len(edges) - 1)]
            twin = ax.twinx()
            twin.step(edges, [*rate, rate[-1]], where="post", color="tab:blue", lw=1.5)
            twin.set_ylim(-0.02, 1.02)
            twin.set_ylabel("success rate per bin", color="tab:blue")
        ax.set_title(f"final error and success over {column}", fontsize=10)
    for ax in cells[k:]:
        if not columns and ax is cells[0]:
            counts = [(verdicts == v).sum() for v in shown]
            ax.bar(shown, counts, color=[VERDICT_COLOURS[v] for v in shown])
            ax.set_title("cases by verdict (no numeric swept value)")
            continue
        ax.axis("off")
    fig.suptitle(f"campaign outcome: {reached.sum()} of {len(rows)} cases reached the goal")
    return _save(fig, Path(path))
