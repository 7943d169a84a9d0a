"""A progress bar for closed loops, the one the CLI prints; usable from Python too."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import IO, Any


def progress_printer(stream: IO[str] | None = None, lines: int = 20) -> Callable[[Any], None]:
    """A callback for ``simulate(..., progress=...)`` printing a bar to ``stream`` (stderr).

    On a terminal one line is redrawn in place; elsewhere (a log, a notebook) about
    ``lines`` lines are printed over the run, and a line for every fallback.
    """
    stream = stream or sys.stderr
    start = time.perf_counter()
    is_tty = stream.isatty()

    def show(p) -> None:
        width = 30
        done = int(width * p.step / p.steps)
        bar = "#" * done + "-" * (width - done)
        line = (
            f"[{bar}] step {p.step}/{p.steps}  t = {p.t:6.1f} s  solve {1e3 * p.info.solve_time:6.1f} ms"
            f"  |e_pose| = {p.error_norm:7.4f}  wall {time.perf_counter() - start:6.1f} s"
            + ("  FALLBACK" if p.info.fallback else "")
        )
        if is_tty:
            stream.write("\r" + line)
            if p.step == p.steps:
                stream.write("\n")
        elif p.step % max(1, p.steps // lines) == 0 or p.step == p.steps or p.info.fallback:
            stream.write(line + "\n")
        stream.flush()

    return show
