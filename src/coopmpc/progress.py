"""What a run is doing, as the CLI prints it; usable from Python too.

:func:`progress_printer` draws the bar of a closed loop; :func:`log_to_stderr` prints the
steps before and after it (building the model, compiling each function and its size,
setting up the solver, auditing, plotting), which coopmpc reports on the standard
``logging`` logger ``coopmpc``.
"""

from __future__ import annotations

import logging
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


class _Elapsed(logging.Formatter):
    """``[  12.3 s] message``: the time since the handler was made."""

    def __init__(self) -> None:
        super().__init__()
        self.start = time.perf_counter()

    def format(self, record: logging.LogRecord) -> str:
        return f"[{time.perf_counter() - self.start:7.1f} s] {record.getMessage()}"


def log_to_stderr(level: int = logging.INFO, stream: IO[str] | None = None) -> logging.Handler:
    """Print coopmpc's progress messages (the logger ``coopmpc``) to ``stream`` (stderr).

    Returns the handler (``logging.getLogger("coopmpc").removeHandler(h)`` stops it);
    calling it again replaces the earlier one. ``logging.DEBUG`` adds every cache hit.
    """
    logger = logging.getLogger("coopmpc")
    for old in [h for h in logger.handlers if getattr(h, "coopmpc_stderr", False)]:
        logger.removeHandler(old)
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(_Elapsed())
    handler.setLevel(level)
    handler.coopmpc_stderr = True  # type: ignore[attr-defined]
    logger.addHandler(handler)
    logger.setLevel(level)
    return handler
