"""Benchmark: each scenario with each solver back-end in one process, printed as one table.

Speed is measured here, never asserted in tests. Variants are compared as ratios
measured in the same run (``speed-up`` is the median solve time of ``ipopt``
divided by the back-end's, on the same scenario).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from coopmpc.analysis.metrics import compute_metrics
from coopmpc.scenario import load_scenario
from coopmpc.simulate import simulate

COLUMNS = (
    ("scenario", "{}"),
    ("solver", "{}"),
    ("median ms", "{:.1f}"),
    ("p95 ms", "{:.1f}"),
    ("max ms", "{:.1f}"),
    ("loop wall s", "{:.1f}"),
    ("real-time x", "{:.2f}"),
    ("iters", "{:.1f}"),
    ("fallbacks", "{}"),
    ("final err m", "{:.2e}"),
    ("min clear m", "{:.3f}"),
    ("ok", "{}"),
    ("speed-up", "{}"),
)


def run_benchmark(
    scenarios: list[str], solvers: list[str], duration: float | None = None, out_dir: Path | None = None
) -> list[dict]:
    """Run every (scenario, solver) pair; returns one row of measurements per pair."""
    rows = []
    for name in scenarios:
        sc = load_scenario(name)
        for solver in solvers:
            out = out_dir / f"{name}-{solver}" if out_dir else None
            result = simulate(sc, solver=solver, duration=duration, out_dir=out)
            m = compute_metrics(result, sc)
            sim_time = len(result.t_sample) * sc.controller.h
            loop_wall = result.meta["wall_time"] - result.meta["build_time"]
            rows.append(
                {
                    "scenario": name,
                    "solver": solver,
                    "median ms": 1e3 * m.solve_time_median,
                    "p95 ms": 1e3 * m.solve_time_p95,
                    "max ms": 1e3 * m.solve_time_max,
                    "loop wall s": loop_wall,
                    "real-time x": sim_time / loop_wall,
                    "iters": float(np.mean(result.iterations)),
                    "fallbacks": m.fallbacks,
                    "final err m": m.final_position_error,
                    "min clear m": min(m.min_clearance.values()) if m.min_clearance else float("nan"),
                    "ok": "yes" if m.ok else "NO",
                    "build s": result.meta["build_time"],
                }
            )
    for row in rows:
        ref = [r for r in rows if r["scenario"] == row["scenario"] and r["solver"] == "ipopt"]
        row["speed-up"] = f"{ref[0]['median ms'] / row['median ms']:.1f}x" if ref else "-"
    return rows


def format_table(rows: list[dict]) -> str:
    """A fixed-width text table."""
    cells = [[fmt.format(r[c]) for c, fmt in COLUMNS] for r in rows]
    widths = [max(len(c), *(len(row[k]) for row in cells)) for k, (c, _) in enumerate(COLUMNS)]
    lines = ["  ".join(c.rjust(w) for (c, _), w in zip(COLUMNS, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's command-line arguments (shared by ``coopmpc bench`` and benchmarks/run.py)."""
    parser.add_argument("scenarios", nargs="*", default=["paper-1", "paper-2"])
    parser.add_argument("--solvers", nargs="+", default=["ipopt"])
    parser.add_argument("--duration", type=float, help="simulated time [s] (default: each scenario's)")
    parser.add_argument("--out", type=Path, help="keep each run's result in this folder")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")


def run_from_args(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""
    rows = run_benchmark(args.scenarios, args.solvers, args.duration, args.out)
    print(format_table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python benchmarks/run.py``: the same as ``coopmpc bench``."""
    parser = argparse.ArgumentParser(prog="benchmarks/run.py", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
