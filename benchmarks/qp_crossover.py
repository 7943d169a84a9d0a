"""Where the condensed QP (DAQP) stops paying: ``python benchmarks/qp_crossover.py``.

``rti``'s step with ``qp: daqp`` (the QP condensed onto the inputs, DAQP's dual active set
with a hot start) and with ``qp: hpipm`` (the stage-wise QP, HPIPM's Riccati interior
point), on paper-2's line of three agents (12 inputs per interval) over horizons of 3 to
20 intervals and on paper-1 (8 inputs) over 3 to 15; the same closed loop, the two QP
solvers back to back per horizon. Prints one table: the inputs over the horizon (N nu, what
``qp: auto`` decides by), the median step (preparation and feedback together, the way
``coopmpc.simulate`` runs it) and the median feedback of each, and their ratios. The
condensing grows with the cube of N, HPIPM's recursion with N: the crossover is where the
ratio of the steps passes 1.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from coopmpc import build, load_scenario, simulate
from coopmpc.bench import WAIT, team_scenario


def variant(team: str, intervals: int):
    """The scenario of one row: paper-2's line of three agents or paper-1, N intervals."""
    if team == "paper-2":
        return team_scenario(3, intervals)
    sc = load_scenario("paper-1")
    return sc.with_changes({"controller.horizon": round(intervals * sc.controller.h, 10)})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40, help="closed-loop samples per run")
    parser.add_argument("--paper-2", type=int, nargs="*", default=[3, 5, 8, 10, 15, 20], dest="paper2")
    parser.add_argument("--paper-1", type=int, nargs="*", default=[3, 5, 8, 10, 15], dest="paper1")
    args = parser.parse_args(argv)
    rows = []
    for team, horizons in (("paper-1", args.paper1), ("paper-2", args.paper2)):
        for n in horizons:
            problem = build(variant(team, n))  # once: both QP solvers share the compiled code
            timing = {}
            for qp in ("daqp", "hpipm"):
                result = simulate(
                    problem,
                    solver="rti",
                    duration=args.steps * problem.config.h,
                    solver_options={**WAIT, "qp": qp},
                )
                timing[qp] = (
                    1e3 * float(np.median(result.solve_time[1:])),
                    1e3 * float(np.median(result.feedback_time[1:])),
                    int(np.sum(result.fallback)),
                )
            nu = problem.system.nu
            rows.append((team, n, n * nu, *timing["daqp"], *timing["hpipm"]))
            print(f"{team} N={n} done", file=sys.stderr, flush=True)
    head = (
        "team",
        "N",
        "N nu",
        "daqp step ms",
        "daqp fb ms",
        "fallbacks",
        "hpipm step ms",
        "hpipm fb ms",
        "fallbacks",
    )
    print("| " + " | ".join(head) + " | step daqp/hpipm |")
    print("|" + "---|" * (len(head) + 1))
    for team, n, inputs, ds, df, dfb, hs, hf, hfb in rows:
        cells = [
            team,
            n,
            inputs,
            f"{ds:.2f}",
            f"{df:.2f}",
            dfb,
            f"{hs:.2f}",
            f"{hf:.2f}",
            hfb,
            f"{ds / hs:.2f}",
        ]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
