"""One self-contained HTML page per run or campaign: ``report.html``, opened in any browser.

A run's report holds the verdict (and, when it is not OK, its first failure explained),
the animation, the metrics table, every figure, the scenario and the solver; a campaign's
holds its summary, the outcome plot, the table of cases with the worst ones first and
linked to their own reports (when the runs were kept). Everything is embedded (figures
and video as base64), so the file can be mailed or archived alone. The page marks on its
``<body>`` whether the animation loaded (``data-animation``) and any script error
(``data-errors``), which the tests read in a headless browser.
"""

from __future__ import annotations

import base64
import html
import json
import logging
from pathlib import Path
from typing import Any

import yaml

from coopmpc.files import write_text_atomic

log = logging.getLogger(__name__)

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; }
.verdict { padding: 0.8em 1.2em; border-radius: 6px; font-size: 1.1em; margin: 1em 0; }
.ok { background: #e3f5e1; border: 1px solid #5a5; } .bad { background: #fbe5e1; border: 1px solid #c55; }
table { border-collapse: collapse; font-size: 0.9em; } td, th { padding: 0.25em 0.7em; text-align: left; }
tr:nth-child(even) { background: #f4f4f4; } th { background: #e8e8e8; }
td:last-child { min-width: 28em; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; } figure img { max-width: 520px; }
figcaption { font-size: 0.85em; color: #555; } pre { background: #f6f6f6; padding: 1em; overflow-x: auto; }
video, .animation { max-width: 100%; border: 1px solid #ccc; }
"""

SCRIPT = """
document.body.dataset.errors = "";
window.addEventListener("error", e => { document.body.dataset.errors += (e.message || "error") + ";"; });
const media = document.getElementById("animation");
if (media) {
  const ok = () => { document.body.dataset.animation = "loaded"; };
  const bad = () => { document.body.dataset.animation = "error"; };
  if (media.tagName === "VIDEO") {
    if (media.readyState >= 2) ok(); else { media.addEventListener("loadeddata", ok); }
    media.addEventListener("error", bad);
  } else {
    if (media.complete && media.naturalWidth > 0) ok(); else { media.addEventListener("load", ok); }
    media.addEventListener("error", bad);
  }
} else { document.body.dataset.animation = "none"; }
"""

MIME = {".png": "image/png", ".gif": "image/gif", ".mp4": "video/mp4"}

#: Figures of a run in the order a reader wants them; others follow by name.
FIGURE_ORDER = ("paths_top", "clearance", "object_errors", "object_velocities", "paths_side", "estimates")


def _data_uri(path: Path) -> str:
    return f"data:{MIME[path.suffix]};base64," + base64.b64encode(path.read_bytes()).decode()


def _page(title: str, body: str) -> str:
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{STYLE}</style></head><body>\n{body}\n<script>{SCRIPT}</script></body></html>\n"
    )


def _table(rows: list[list[Any]], header: list[str] | None = None) -> str:
    head = "" if header is None else "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"
    cells = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table>{head}{cells}</table>"


def _animation_html(path: Path | None) -> str:
    if path is None:
        return "<p>No animation (the run has fewer than two recorded points).</p>"
    uri = _data_uri(path)
    if path.suffix == ".mp4":
        return f'<video id="animation" controls autoplay muted loop playsinline src="{uri}"></video>'
    return f'<img id="animation" class="animation" alt="animation of the run" src="{uri}">'


def _explanation(metrics) -> str:
    """The verdict in words: what held, or what failed first and what came near its bound."""
    if metrics.ok:
        return (
            f"OK: the object reached its goal (1 cm, 0.01 rad) at t = {metrics.time_to_converge:.1f} s; "
            "no state constraint was violated at any recorded point, no input left its bound, no "
            "fallback was needed and the grasps stayed rigid."
        )
    parts = []
    if not metrics.complete:
        parts.append(f"the run did not finish ({html.escape(metrics.status)})")
    if metrics.first_failure:
        parts.append(f"the first failure: {html.escape(metrics.first_failure)}")
    if metrics.violation_points:
        parts.append(
            f"{metrics.violation_points} recorded points violate a constraint ("
            + ", ".join(f"{html.escape(k)} x{v}" for k, v in metrics.violations.items())
            + ")"
        )
    parts += [html.escape(n) for n in metrics.notes if not n.startswith("run incomplete")]
    if not metrics.converged and not parts:
        parts.append(
            f"it did not reach the goal: {metrics.final_position_error:.3g} m and "
            f"{metrics.final_angle_error:.3g} rad from it at the end"
        )
    return "NOT OK: " + "; ".join(parts) + "."


def run_report(folder: str | Path, animation: str | None = "auto", view: str = "top") -> Path:
    """Write ``folder/report.html`` for the run in ``folder`` (its ``result.npz``): the plots
    missing are drawn, the animation made (``animation``: ``mp4``, ``gif``, ``auto`` (MP4 when
    ffmpeg is there) or None for none)."""
    from coopmpc.analysis.animation import animate, animation_path, default_format
    from coopmpc.analysis.metrics import compute_metrics, metrics_rows
    from coopmpc.analysis.plots import plot_result
    from coopmpc.result import load_result

    folder = Path(folder)
    result = load_result(folder)
    meta = result.meta
    log.info("report of %s: auditing every constraint at the %d recorded points", folder, len(result.t))
    metrics = compute_metrics(result)
    if not list(folder.glob("*.png")):
        log.info("drawing the plots into %s", folder)
        plot_result(result, folder)
    clip = None
    if animation is not None and len(result.t) >= 2:
        fmt = default_format() if animation == "auto" else animation
        clip = animation_path(folder, view, fmt)
        if not clip.exists() or clip.stat().st_mtime < (folder / "result.npz").stat().st_mtime:
            log.info("animating the run (%s view) into %s", view, clip)
            animate(result, clip, view=view)
    order = {name: k for k, name in enumerate(FIGURE_ORDER)}
    figures = sorted(folder.glob("*.png"), key=lambda p: (order.get(p.stem, len(order)), p.stem))
    scenario = yaml.safe_dump(meta.get("scenario", {}), sort_keys=False, width=100)
    options = json.dumps(meta.get("solver_options", {}))
    body = [
        f"<h1>{html.escape(meta['name'])}</h1>",
        f"<p>{html.escape(' '.join(str(meta.get('scenario', {}).get('description', '')).split()))}</p>",
        f'<div class="verdict {"ok" if metrics.ok else "bad"}">{_explanation(metrics)}</div>',
        "<h2>The run</h2>",
        _animation_html(clip),
        "<h2>Metrics</h2>",
        _table([[html.escape(k), html.escape(v)] for k, v in metrics_rows(metrics)]),
        "<h2>Figures</h2>",
        "".join(
            f'<figure><img alt="{p.stem}" src="{_data_uri(p)}"><figcaption>{p.name}</figcaption></figure>'
            for p in figures
        ),
        "<h2>Solver</h2>",
        _table(
            [
                ["solver", html.escape(str(meta.get("solver")))],
                ["options", html.escape(options)],
                ["sampling period h", f"{meta.get('h')} s"],
                ["horizon", f"{meta.get('horizon')} s"],
                ["coopmpc", html.escape(str(meta.get("coopmpc_version")))],
            ]
        ),
        "<h2>Scenario</h2>",
        f"<details><summary>the scenario as run (YAML)</summary><pre>{html.escape(scenario)}</pre></details>",
    ]
    path = folder / "report.html"
    write_text_atomic(path, _page(f"coopmpc: {meta['name']}", "\n".join(body)))
    return path


#: Columns of a campaign's table shown in its report, with their headings (after the drawn values).
CASE_COLUMNS = {
    "verdict": "verdict",
    "final_position_error": "final error [m]",
    "min_clearance": "min clearance [m]",
    "violations": "violated points",
    "fallbacks": "fallbacks",
    "solve_time_p95": "solve p95 [ms]",
    "wall_time": "wall [s]",
    "reason": "why (when not reached)",
}


def _cell(value: Any, column: str = "") -> str:
    if column == "solve_time_p95" and isinstance(value, float):
        value = 1e3 * value
    if isinstance(value, float):
        return f"{value:.4g}"
    return html.escape("" if value is None else str(value))


def _without_nulls(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _without_nulls(v) for k, v in data.items() if v is not None}
    if isinstance(data, list):
        return [_without_nulls(v) for v in data]
    return data


def campaign_report(folder: str | Path, worst: int = 5, animation: str | None = "auto") -> Path:
    """Write ``folder/report.html`` for a campaign: its summary, the outcome plot, and the
    table of cases, the failed ones first; the ``worst`` failed cases whose runs were kept
    get reports of their own, linked from the table."""
    from coopmpc.campaign import Campaign, format_summary, worst_first

    folder = Path(folder)
    campaign = Campaign(folder)
    summary_file = folder / "summary.json"
    if not summary_file.exists():
        raise FileNotFoundError(f"{folder}: no campaign summary here (written by 'coopmpc sweep')")
    summary = json.loads(summary_file.read_text())
    rows = worst_first(campaign.rows())
    linked = {}
    for row in [r for r in rows if not r.get("reached")][:worst]:
        run = folder / "runs" / row["case"]
        if (run / "result.npz").exists():
            linked[row["case"]] = run_report(run, animation).relative_to(folder)
    from coopmpc.analysis.plots import swept_columns

    axes = swept_columns(rows, summary.get("axes", []))
    header = ["case", *axes, *CASE_COLUMNS.values()]
    table = []
    for r in rows:
        case = html.escape(r["case"])
        if r["case"] in linked:
            case = f'<a href="{linked[r["case"]]}">{case}</a>'
        table.append([case, *(_cell(r.get(c), c) for c in [*axes, *CASE_COLUMNS])])
    spec = json.loads((folder / "campaign.json").read_text())
    outcome = folder / "outcome.png"
    body = [
        f"<h1>Campaign: {html.escape(folder.name)}</h1>",
        f"<p>{summary['cases']} cases of {html.escape(str(spec['spec']['scenario']))}</p>",
        f'<div class="verdict {"ok" if summary["reached"] == summary["finished"] else "bad"}">'
        f"<pre>{html.escape(format_summary(summary))}</pre></div>",
        f'<img alt="outcome" src="{_data_uri(outcome)}" style="max-width:100%">' if outcome.exists() else "",
        "<h2>Cases (failed first, the worst linked to their reports when the runs were kept)</h2>",
        _table(table, header),
        "<h2>Spec</h2>",
        f"<pre>{html.escape(yaml.safe_dump(_without_nulls(spec['spec']), sort_keys=False))}</pre>",
    ]
    path = folder / "report.html"
    write_text_atomic(path, _page(f"coopmpc campaign {folder.name}", "\n".join(body)))
    return path


def report(folder: str | Path, animation: str | None = "auto", view: str = "top") -> Path:
    """``report.html`` of a run folder or a campaign folder (whichever ``folder`` holds)."""
    folder = Path(folder)
    if (folder / "campaign.json").exists():
        return campaign_report(folder, animation=animation)
    return run_report(folder, animation, view)
