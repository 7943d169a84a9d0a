"""The loader's campaign: thousands of seeded mutants and the special files, as a table.

Run with ``python benchmarks/loader_fuzz.py [--count 2000] [--seed 14]``. Every file goes
through ``load_scenario``; an accepted one of a scenario without URDF robots through
``build`` (what ``coopmpc check`` runs) and, if that accepts it too, two samples of its
closed loop with ``rti`` on the virtual machine. Counted: tracebacks (any exception other
than ScenarioError), loads over 2 s, rejections that name neither the file nor a field,
and accepted files that then fail at run time (what ``check`` should have found).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from scenario_mutants import mutants, special_files  # noqa: E402

os.environ.setdefault("COOPMPC_COMPILE", "0")
import coopmpc  # noqa: E402
from coopmpc.scenario import ScenarioError  # noqa: E402

BUILDABLE = ("paper-1", "paper-2")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=14)
    args = parser.parse_args()
    names = ("paper-1", "paper-2", "paper-1-as-printed", "ground-4-3d", "aerial-2-bar", "tiago-3-table")
    files = list(mutants(args.count, args.seed, names)) + [(f"paper-1: {k}", c) for k, c in special_files()]
    folder = Path(tempfile.mkdtemp(prefix="coopmpc-fuzz-"))
    path = folder / "mutant.yaml"
    counts: Counter = Counter()
    slow, unnamed, crashes, late = [], [], [], []
    times = []
    for label, content in files:
        path.write_bytes(content)
        start = time.perf_counter()
        try:
            scenario = coopmpc.load_scenario(path)
            counts["accepted by load"] += 1
        except ScenarioError as e:
            counts["rejected by load"] += 1
            if str(path) not in str(e):
                unnamed.append((label, str(e)[:200]))
            scenario = None
        except Exception:  # noqa: BLE001 - counted, that is the point
            crashes.append((label, traceback.format_exc(limit=3)[-400:]))
            scenario = None
        elapsed = time.perf_counter() - start
        times.append(elapsed)
        if elapsed > 2.0:
            slow.append((label, elapsed))
        if scenario is None or label.split(":")[0] not in BUILDABLE:
            continue
        try:
            problem = coopmpc.build(scenario)
        except ScenarioError:
            counts["rejected by build"] += 1
            continue
        except Exception:  # noqa: BLE001
            crashes.append((label + " (build)", traceback.format_exc(limit=3)[-400:]))
            continue
        counts["accepted by build"] += 1
        try:
            result = coopmpc.simulate(problem, solver="rti", duration=2 * problem.config.h)
            if not result.complete:
                late.append((label, result.meta["status"][:160]))
        except Exception:  # noqa: BLE001
            late.append((label, traceback.format_exc(limit=2)[-300:]))
    print(
        f"files: {len(files)} ({args.count} mutants of {len(names)} built-ins, seed {args.seed}, "
        f"{len(special_files())} special)"
    )
    for key, value in counts.items():
        print(f"  {key:<22} {value}")
    print(f"  tracebacks             {len(crashes)}")
    print(f"  loads over 2 s         {len(slow)} (slowest {max(times):.2f} s)")
    print(f"  rejections unnamed     {len(unnamed)}")
    print(f"  accepted, failed run   {len(late)}")
    for title, rows in (("traceback", crashes), ("slow", slow), ("unnamed", unnamed), ("failed run", late)):
        for row in rows[:10]:
            print(f"{title}: {row}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
