"""The object's mass wrong by -40 % to +40 %: where the team ends, with and without the load estimator.

Run with ``python benchmarks/mass_study.py [--team paper-1 paper-2] [--solver rti]
[--errors -40 -30 ... 40] [--out DIR]``. For every team and every mass error the plant's
object is that much heavier or lighter than the controller's model, and the closed loop
runs twice: with the model's nominal load, and with ``controller.estimator`` (its
defaults). Prints one row per run (final position and angle error, reached within 1 cm
and 0.01 rad, violations, fallbacks, the mass estimate's error half way) and writes
``mass_study.png``: the final error against the mass error, both variants, one panel
per team (reached runs filled, the others hollow, violations at recorded points noted),
and ``rows.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import coopmpc  # noqa: E402
from coopmpc.analysis import compute_metrics  # noqa: E402
from coopmpc.files import write_text_atomic  # noqa: E402


def run_case(team: str, error: float, estimate: bool, solver: str, out: Path | None) -> dict:
    """One closed loop: the plant's object ``error`` per cent heavier, the estimator on or off."""
    sc = coopmpc.load_scenario(team)
    changes: dict[str, object] = {"plant.object.mass": (1 + error / 100) * sc.object.mass}
    if estimate:
        changes["controller.estimator"] = {}
    sc = sc.with_changes(changes)
    label = f"{team}-mass{error:+.0f}-{'estimator' if estimate else 'nominal'}"
    result = coopmpc.simulate(sc, solver=solver, out_dir=out / label if out else None)
    m = compute_metrics(result)
    return {
        "team": team,
        "mass error %": error,
        "estimator": estimate,
        "final err m": m.final_position_error,
        "final err rad": m.final_angle_error,
        "reached": bool(m.converged and m.complete),
        "violations": m.violation_points + m.u_bound_violations,
        "fallbacks": m.fallbacks,
        "mass est err %": 100 * m.mass_estimate_error_half_way,
        "status": result.meta["status"],
    }


def plot(rows: list[dict], teams: list[str], path: Path) -> Path:
    """Final position error against the mass error, with and without the estimator."""
    fig, axes = plt.subplots(1, len(teams), figsize=(5.5 * len(teams), 4), squeeze=False)
    for ax, team in zip(axes[0], teams, strict=True):
        for estimate, colour, label in ((False, "tab:red", "nominal load"), (True, "tab:blue", "estimator")):
            mine = sorted(
                (r for r in rows if r["team"] == team and r["estimator"] == estimate),
                key=lambda r: r["mass error %"],
            )
            if not mine:
                continue
            x = [r["mass error %"] for r in mine]
            y = [max(r["final err m"], 1e-10) for r in mine]
            ax.plot(x, y, color=colour, lw=1, label=label)
            for r, yk in zip(mine, y, strict=True):
                ax.plot(r["mass error %"], yk, "o", color=colour, mfc=colour if r["reached"] else "white")
                if r["violations"]:
                    ax.annotate(
                        f"{r['violations']} violated",
                        (r["mass error %"], yk),
                        textcoords="offset points",
                        xytext=(0, 7),
                        ha="center",
                        fontsize=7,
                        color=colour,
                    )
        ax.axhline(0.01, color="0.4", ls="--", lw=1, label="goal tolerance 1 cm")
        ax.set_yscale("log")
        low, high = ax.get_ylim()
        ax.set_ylim(low, high * 10)  # room for the notes above the highest points
        ax.set_xlabel("plant's object mass against the model's [%]")
        ax.set_ylabel("final position error [m]")
        ax.set_title(f"{team}: where the team ends (filled: reached)")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--team", nargs="+", default=["paper-1", "paper-2"])
    parser.add_argument("--solver", default="rti")
    parser.add_argument("--errors", nargs="+", type=float, default=[-40, -30, -20, -10, 0, 10, 20, 30, 40])
    parser.add_argument(
        "--out", type=Path, default=Path("mass-study"), help="results, rows.json and the plot"
    )
    parser.add_argument("--keep-runs", action="store_true", help="keep every run's result folder too")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    heads = ("team", "mass", "estimator", "err m", "err rad", "reached", "viol", "fb", "mass est %")
    widths = (8, 6, 9, 9, 9, 7, 5, 4, 10)
    print(" ".join(f"{h:>{w}}" for h, w in zip(heads, widths, strict=True)))
    for team in args.team:
        for error in args.errors:
            for estimate in (False, True):
                r = run_case(team, error, estimate, args.solver, args.out if args.keep_runs else None)
                rows.append(r)
                write_text_atomic(args.out / "rows.json", json.dumps(rows, indent=1))
                print(
                    f"{team:>8} {error:+5.0f}% {'on' if estimate else 'off':>9} {r['final err m']:9.2e} "
                    f"{r['final err rad']:9.2e} {'yes' if r['reached'] else 'NO':>7} {r['violations']:5d} "
                    f"{r['fallbacks']:4d} {r['mass est err %']:10.2f}",
                    flush=True,
                )
    print(f"plot: {plot(rows, args.team, args.out / 'mass_study.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
