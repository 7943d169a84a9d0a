"""The examples run as a user runs them (briefly, on the virtual machine)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run_example(name: str, *args: str, cwd: Path) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_realtime_loop_runs_and_reports_its_phases(tmp_path):
    out = run_example("realtime_loop.py", "--duration", "1.0", cwd=tmp_path)
    assert "ticks 10" in out and "fallbacks 0" in out
    assert "median preparation" in out and "feedback" in out
    assert "new goal" in out


def test_custom_scenario_runs(tmp_path):
    out = run_example("custom_scenario.py", "--duration", "0.3", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert "verdict" in out
    assert (tmp_path / "run" / "result.npz").exists()
