"""Ctrl-C and SIGTERM that stop a run, wherever they arrive.

CasADi catches an interrupt inside a solve (IPOPT reports it and returns as if nothing
happened), so a handler that only raises is not enough: :func:`interruptible` installs
handlers for SIGINT and SIGTERM that record the signal *and* raise :class:`Interrupted`,
and the closed loop calls :func:`check` after each solve and each plant step, so a signal
swallowed inside a solver stops the run at the next check (at most one solve later).
The first signal stops the run, whose result is then written whole; a second one exits
at once (with the conventional code 128 + signal), after removing the temporary files
being written (:data:`coopmpc.files.PENDING`).

Nested use (the CLI around a run, the run itself) shares one state; the handlers are
installed by the outermost and restored when it ends. Off the main thread (where
Python cannot install handlers) it does nothing.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from coopmpc.files import PENDING

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal; ``exit_code`` is 128 + its number (130, 143)."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(f"interrupted by {signal.Signals(signum).name}")

    @property
    def name(self) -> str:
        """SIGINT or SIGTERM."""
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """The shell's exit code of a process ended by this signal."""
        return 128 + self.signum


_state: dict = {"depth": 0, "received": None, "previous": {}, "deferred": 0}


def _handler(signum: int, frame: object) -> None:
    if _state["received"] is not None:  # the second: out now, leaving no temporary file
        for path in list(PENDING):
            Path(path).unlink(missing_ok=True)
        os._exit(128 + signum)
    _state["received"] = signum
    if not _state["deferred"]:
        raise Interrupted(signum)


@contextmanager
def deferred() -> Iterator[None]:
    """Within this block a first signal is only recorded (a result being written is finished);
    a second still exits at once."""
    _state["deferred"] += 1
    try:
        yield
    finally:
        _state["deferred"] -= 1


@contextmanager
def interruptible() -> Iterator[None]:
    """Within this block SIGINT and SIGTERM raise :class:`Interrupted` (see the module doc)."""
    main = threading.current_thread() is threading.main_thread()
    if main and _state["depth"] == 0:
        _state["received"] = None
        _state["previous"] = {s: signal.signal(s, _handler) for s in SIGNALS}
    _state["depth"] += main
    try:
        yield
    finally:
        _state["depth"] -= main
        if main and _state["depth"] == 0:
            for s, h in _state["previous"].items():
                signal.signal(s, h)
            _state["received"] = None


def received() -> int | None:
    """The signal received within the current :func:`interruptible` block, if any."""
    return _state["received"]


def check() -> None:
    """Raise :class:`Interrupted` if a signal arrived (and was swallowed somewhere) since."""
    if _state["received"] is not None:
        raise Interrupted(_state["received"])
