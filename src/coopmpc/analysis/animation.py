"""An animation of a run: the team moving among the obstacles, drawn from the result alone.

Each frame shows every obstacle where it was then, the goal, the object and every body's
bounding ellipsoid, each agent's links (its link frames' origins joined in chain order, from
the recorded joint states: joint lists and URDF agents alike), the paths so far and a clock.
The top view projects the ellipsoids on the ground (their shadows); the 3-D view draws them
as wire frames. MP4 is written through ``imageio-ffmpeg`` (a wheel shipping ffmpeg, the
``video`` extra); GIF needs nothing beyond matplotlib and Pillow.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402

from coopmpc.analysis.metrics import goal_at_points, time_to_converge  # noqa: E402
from coopmpc.analysis.plots import _draw_guide, _ellipse_shadow  # noqa: E402
from coopmpc.result import Result  # noqa: E402
from coopmpc.system import selection_matrix  # noqa: E402

FORMATS = ("mp4", "gif")
ANIMATION_VIEWS = ("top", "3d")


def ffmpeg_path() -> str | None:
    """The ffmpeg that ``imageio-ffmpeg`` ships (None: not installed)."""
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    return imageio_ffmpeg.get_ffmpeg_exe()


def default_format() -> str:
    """``mp4`` when ffmpeg is available (the ``video`` extra), else ``gif``."""
    return "mp4" if ffmpeg_path() else "gif"


def animation_path(folder: str | Path, view: str, fmt: str) -> Path:
    """Where a run folder's animation goes unless told: ``animation_<view>.<format>``."""
    return Path(folder) / f"animation_{view}.{fmt}"


def frame_indices(t: np.ndarray, fps: int, seconds: float, until: float | None = None) -> np.ndarray:
    """Recorded points shown: evenly spaced in time up to ``until`` (default: the end), at
    most ``fps * seconds`` of them, the first and the last shown always."""
    if len(t) == 0:
        return np.zeros(0, int)
    end = t[-1] if until is None else min(t[-1], until)
    count = max(1, int(np.searchsorted(t, end, side="right")))
    n = int(max(2, fps * seconds))
    if count <= n:  # a short run: every point
        return np.arange(count)
    return np.unique(np.searchsorted(t, np.linspace(t[0], end, n)).clip(0, count - 1))


def _agents(result: Result) -> list[str]:
    meta = result.meta
    return [n for n, kind in zip(meta["body_names"], meta["body_kinds"], strict=True) if kind == "agent"]


def _link_slices(result: Result) -> list[slice]:
    counts = result.meta.get("link_counts") or []
    ends = np.cumsum(counts)
    return [slice(int(e - c), int(e)) for c, e in zip(counts, ends, strict=True)]


def _extent(result: Result, dims: list[int], margin: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Corners of a box holding every body, obstacle and the goal over the run."""
    pts = [result.body_center.reshape(-1, 3)]
    for z in range(result.obstacle_center.shape[1]):
        r = np.sqrt(np.linalg.eigvalsh(np.linalg.inv(result.obstacle_shape[0, z])).max())
        pts += [result.obstacle_center[:, z] - r, result.obstacle_center[:, z] + r]
    b = result.body_center.shape[1]
    for k in range(b):
        r = np.sqrt(np.linalg.eigvalsh(np.linalg.inv(result.body_shape[0, k])).max())
        pts += [result.body_center[:, k] - r, result.body_center[:, k] + r]
    if result.link_points.shape[1]:
        pts.append(result.link_points.reshape(-1, 3))
    allp = np.concatenate(pts)[:, dims]
    return allp.min(axis=0) - margin, allp.max(axis=0) + margin


def _wire(ax, center: np.ndarray, shape: np.ndarray, **kw):
    """An ellipsoid {p: (p - c)^T P (p - c) <= 1} as a coarse wire frame."""
    w, V = np.linalg.eigh(np.linalg.inv(shape))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 13), np.linspace(0, np.pi, 7))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
    p = center + (sphere * np.sqrt(w)) @ V.T
    return ax.plot_wireframe(p[..., 0], p[..., 1], p[..., 2], rstride=1, cstride=1, **kw)


def animate(
    result: Result,
    path: str | Path,
    view: str = "top",
    fps: int = 15,
    seconds: float = 15.0,
    dpi: int = 90,
    settled: float | None = 5.0,
) -> Path:
    """Write the run's animation to ``path`` (``.mp4`` or ``.gif`` by its suffix).

    ``seconds``: the video's length at most (the run is sped up to fit; a short run plays
    every recorded point); ``view``: ``top`` (x-y) or ``3d``; ``settled``: a run that
    converged ends this long after it did (None: at its end).
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"animation file {path.name}: the format is chosen by its suffix, .mp4 or .gif")
    if view not in ANIMATION_VIEWS:
        raise ValueError(f"view {view!r}: choose one of {', '.join(ANIMATION_VIEWS)}")
    if fmt == "mp4" and ffmpeg_path() is None:
        raise ValueError("MP4 needs ffmpeg: pip install 'coopmpc[video]' (imageio-ffmpeg), or write a .gif")
    if len(result.t) < 2:
        raise ValueError("the result has fewer than two recorded points: nothing moves to animate")
    meta = result.meta
    agents = _agents(result)
    n_b = len(meta["body_names"])
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    S = selection_matrix(tuple(meta["task"]))
    m = len(meta["task"])
    goal = (goal_at_points(result)[:, :m] @ S)[:, :3]
    until = None
    if settled is not None:
        converged = time_to_converge(result)
        until = None if converged is None else converged + settled
    frames = frame_indices(result.t, fps, seconds, until)
    links = _link_slices(result) if result.link_points.shape[1] else []
    three_d = view == "3d"
    dims = [0, 1, 2] if three_d else [0, 1]
    low, high = _extent(result, dims)
    fig = plt.figure(figsize=(8.0, 7.0) if three_d else (8.0, 8.0))
    ax = fig.add_subplot(projection="3d") if three_d else fig.add_subplot()
    p_O = result.object_pose[:, :3]
    speedup = (result.t[frames[-1]] - result.t[0]) / max(len(frames) / fps, 1e-9)

    def static() -> None:
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if three_d:
            ax.set_zlim(low[2], high[2])
            ax.set_zlabel("z [m]")
            ax.set_box_aspect(high - low)
        else:
            ax.set_aspect("equal")
            ax.grid(True, alpha=0.3)
            _draw_guide(ax, meta.get("guide"), S, (0, 1), "top")

    def draw(k: int) -> None:
        ax.clear()
        static()
        for z, name in enumerate(meta["obstacle_names"]):
            c, P = result.obstacle_center[k, z], result.obstacle_shape[k, z]
            if three_d:
                _wire(ax, c, P, color="0.35", lw=0.5, alpha=0.6)
            else:
                ax.add_patch(_ellipse_shadow(c, P, (0, 1), color="0.3", alpha=0.45))
                ax.annotate(name, c[:2], ha="center", va="center", fontsize=8, color="w")
        for b in range(n_b):
            is_obj = b == len(agents)
            colour = "k" if is_obj else colors[b % len(colors)]
            c, P = result.body_center[k, b], result.body_shape[k, b]
            if three_d:
                _wire(ax, c, P, color=colour, lw=0.4, alpha=0.35)
            else:
                ax.add_patch(_ellipse_shadow(c, P, (0, 1), fill=is_obj, fc="0.2", ec=colour, lw=1.2,
                                             ls="-" if is_obj else "--", alpha=0.8))  # fmt: skip
            track = result.body_center[: k + 1, b] if not is_obj else p_O[: k + 1]
            ax.plot(*track[:, dims].T, color=colour, lw=1.0 if not is_obj else 1.8,
                    label="object" if is_obj else agents[b])  # fmt: skip
        for i, sl in enumerate(links):
            pts = result.link_points[k, sl]
            ax.plot(*pts[:, dims].T, "-o", color=colors[i % len(colors)], lw=2.5, ms=3, zorder=5)
            ax.plot(*pts[0, dims], "s", color=colors[i % len(colors)], ms=9, zorder=5)  # the base
        for i, name in enumerate(agents):  # each agent named where its body is now
            where = result.body_center[k, i, dims]
            if three_d:
                ax.text(*where, f" {name}", color=colors[i % len(colors)], fontsize=9)
            else:
                ax.annotate(name, where, xytext=(6, 6), textcoords="offset points", fontsize=9,
                            color=colors[i % len(colors)], weight="bold")  # fmt: skip
        ax.plot(*goal[k, dims], "g*", ms=16, label="goal")
        ax.plot(*p_O[0, dims], "ko", ms=5, label="start")
        clock = (
            f"t = {result.t[k]:5.1f} s  (x{speedup:.0f})" if speedup > 1.5 else f"t = {result.t[k]:5.1f} s"
        )
        if three_d:
            ax.text2D(0.02, 0.95, clock, transform=ax.transAxes, fontsize=12, family="monospace")
        else:
            ax.text(0.02, 0.97, clock, transform=ax.transAxes, fontsize=12, family="monospace", va="top",
                    bbox={"fc": "w", "ec": "0.7", "alpha": 0.9})  # fmt: skip
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(f"{meta['name']} ({meta['solver']}): bodies dashed, bases square, links solid")

    writer = (
        animation.FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])
        if fmt == "mp4"
        else animation.PillowWriter(fps=fps)
    )
    if fmt == "mp4":
        matplotlib.rcParams["animation.ffmpeg_path"] = ffmpeg_path()
    try:  # frame by frame into the writer: FuncAnimation would draw each frame twice
        with writer.saving(fig, str(path), dpi):
            for k in frames:
                draw(int(k))
                writer.grab_frame()
    finally:
        plt.close(fig)
    return path
