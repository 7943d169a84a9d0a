"""Interrupting runs as a user and a machine would, counted: ``python benchmarks/interrupts.py``.

``--signals 20`` runs of ``coopmpc run paper-1`` (compiled, each in a fresh cache so the
first seconds are compiling) get SIGINT or SIGTERM at a seeded random time between 0.5 s
and ``--latest`` s, during the build, a compile, a solve or a plant step; ``--kills 5``
more get SIGKILL. For each: the phase it hit (from the last progress line), how long the
process took to exit after the signal, its exit code, whether ``result.npz`` loads with
consistent arrays, and whether a temporary file was left. (A damaged cache entry is
rebuilt: tests/test_codegen.py.)
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from coopmpc import load_result


def trial(sig: int, delay: float, folder: Path) -> dict:
    out, cache = folder / "run", folder / "cache"
    env = {**os.environ, "COOPMPC_CACHE": str(cache)}
    cmd = [sys.executable, "-m", "coopmpc.cli", "run", "paper-1", "--out", str(out), "--no-plots"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(delay)
    sent = time.perf_counter()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    latency = time.perf_counter() - sent
    steps = [ln for ln in err.splitlines() if "step " in ln]
    phase = f"loop, {steps[-1].split('step ')[1].split()[0]}" if steps else "build / compile"
    whole, samples = "-", "-"
    if (out / "result.npz").exists():
        try:
            r = load_result(out)
            whole = "yes" if len(r.t) == 1 + 10 * len(r.t_sample) else "NO"
            samples = str(len(r.t_sample))
        except Exception as e:  # noqa: BLE001
            whole = f"NO ({type(e).__name__})"
    temp = [p.name for p in folder.rglob("*.tmp")]
    return {
        "signal": signal.Signals(sig).name,
        "after s": f"{delay:.1f}",
        "phase": phase,
        "exit": proc.returncode,
        "stop s": f"{latency:.2f}",
        "result": whole,
        "samples": samples,
        "temp files": len(temp),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--signals", type=int, default=20)
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--latest", type=float, default=40.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    plan = [
        (rng.choice([signal.SIGINT, signal.SIGTERM]), rng.uniform(0.5, args.latest))
        for _ in range(args.signals)
    ]
    plan += [(signal.SIGKILL, rng.uniform(5.0, args.latest)) for _ in range(args.kills)]
    rows = []
    for sig, delay in plan:
        with tempfile.TemporaryDirectory(prefix="coopmpc-intr-") as folder:
            rows.append(trial(sig, delay, Path(folder)))
        print("  ".join(f"{k} {v}" for k, v in rows[-1].items()), flush=True)
    handled = [r for r in rows if r["signal"] != "SIGKILL"]
    stops = sorted(float(r["stop s"]) for r in handled)
    whole = sum(r["result"] == "yes" for r in handled)
    print()
    print(
        f"SIGINT/SIGTERM: {len(handled)} runs; exit codes {sorted({r['exit'] for r in handled})}; "
        f"stop after the signal: median {stops[len(stops) // 2]:.2f} s, max {stops[-1]:.2f} s; "
        f"within 1 s: {sum(s <= 1.0 for s in stops)}; whole results {whole} "
        f"(of {sum(r['result'] != '-' for r in handled)} written); "
        f"temporary files left {sum(r['temp files'] for r in handled)}"
    )
    kills = [r for r in rows if r["signal"] == "SIGKILL"]
    print(
        f"SIGKILL: {len(kills)} runs; results that load {sum(r['result'] == 'yes' for r in kills)} "
        f"(of {sum(r['result'] != '-' for r in kills)} checkpoints written); "
        f"temporary files left {sum(r['temp files'] for r in kills)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
