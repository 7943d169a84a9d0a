"""Ctrl-C and SIGTERM stop a run wherever they arrive, and the result of the samples done is whole.

Each test runs ``coopmpc run`` in its own process (on CasADi's virtual machine), waits until it
is solving (its progress lines) or still building, and signals it, as a user or a job
scheduler would. How fast runs stop is measured in ``benchmarks/interrupts.py``, not here.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from coopmpc import load_result


def start(
    out: Path, scenario: str = "paper-1", solver: str = "ipopt", extra: tuple[str, ...] = ("--no-plots",)
) -> subprocess.Popen:
    env = {**os.environ, "COOPMPC_COMPILE": "0"}
    cmd = [sys.executable, "-m", "coopmpc.cli", "run", scenario, "--solver", solver, "--out", str(out)]
    cmd += extra
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def wait_for_samples(proc: subprocess.Popen, samples: int = 2) -> None:
    """Read the progress lines until the run has done some samples."""
    for line in proc.stderr:
        if "step " in line and int(line.split("step ")[1].split("/")[0]) >= samples:
            return
    raise AssertionError("the run ended before it was signalled")


def signal_after(proc: subprocess.Popen, text: str, sig: int, timeout: float) -> str:
    """Read the log until a line with ``text``, then send ``sig``; the rest of stderr."""
    for line in proc.stderr:
        if text in line:
            break
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=timeout)
    return err


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_the_loop_stops_it_with_a_whole_result(tmp_path, sig, code):
    proc = start(tmp_path)
    wait_for_samples(proc, 40)  # past the first checkpoint's neighbourhood, mid-solve on a busy loop
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err[-2000:]
    result = load_result(tmp_path)  # whole: the layout checks pass
    assert not result.complete and result.meta["status"] == "interrupted"
    assert result.meta["signal"] == signal.Signals(sig).name
    assert len(result.t) == 1 + 10 * len(result.t_sample) >= 1 + 10 * 40
    assert "stopped after" in out and not (tmp_path / "metrics.json").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_signal_during_the_build_stops_at_once_and_says_so(tmp_path):
    proc = start(tmp_path, "ground-4-3d")  # seconds of symbolic work before the first sample
    # built; now transcribing the OCP and setting up IPOPT
    err = signal_after(proc, "running ground-4-3d", signal.SIGTERM, timeout=120)
    assert proc.returncode == 143, err[-2000:]
    assert "before any sample" in err
    assert not (tmp_path / "result.npz").exists()


def test_a_signal_while_auditing_and_drawing_keeps_the_complete_run_and_says_so(tmp_path):
    proc = start(tmp_path, solver="rti", extra=("--duration", "3"))  # then the audit and ten plots
    err = signal_after(proc, "auditing every constraint", signal.SIGINT, timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "stopped while auditing and drawing; the run is complete and kept" in err
    assert "before any sample" not in err
    result = load_result(tmp_path)
    assert result.complete and len(result.t_sample) == 30


def test_a_second_ctrl_c_exits_at_once_leaving_no_temporary_file(tmp_path):
    proc = start(tmp_path)
    wait_for_samples(proc, 5)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
