"""Solver back-ends behind one small interface.

A back-end is built once from an :class:`~coopmpc.ocp.OptimalControlProblem` and
then called at every sample with the measured state and a warm start; it returns
a :class:`Solution` and never raises on a failed solve (``success`` is False and
``status`` says why). It reads the OCP's current parameters and bounds at every
solve, so a changed situation needs nothing of it.

Adding a back-end takes one file: a class with the :class:`Backend` protocol (its
constructor ``(ocp, options, time_limit)``, an ``Options`` model and ``solve``),
decorated with :func:`register`, and an import at the end of this module. Its
``Options`` is a pydantic model that rejects unknown keys and wrong types; it is
checked when a problem is built (so ``coopmpc check`` reports a typo with the
field's name) and again when the back-end is made.
"""

from __future__ import annotations

import difflib
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from coopmpc.ocp import OptimalControlProblem

log = logging.getLogger(__name__)


@dataclass
class Solution:
    """The outcome of one solve.

    ``success``: solved with every slack of the softened state constraints zero (within
    the back-end's ``slack_tol``); ``softened``: solved, but only with some slack, the plan
    then violates state constraints as little as the penalty allows; ``slack``: the slacks
    at the solution relative to their rows' bounds (:class:`~coopmpc.ocp.SoftConstraints`;
    empty for a hard OCP).
    """

    w: np.ndarray
    lam_g: np.ndarray | None  # None: the back-end formed none (rti's steps)
    success: bool
    status: str
    iterations: int
    solve_time: float
    objective: float
    softened: bool = False
    slack: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def max_slack(self) -> float:
        """The largest relative slack (0 without slacks)."""
        return float(np.max(self.slack, initial=0.0))


def judged(
    ocp: OptimalControlProblem, solved: bool, slack: np.ndarray | None, tol: float
) -> tuple[bool, bool, np.ndarray]:
    """(success, softened, slack) of a solve that ``solved`` the (softened) problem with
    slacks ``slack`` (per slack of ``ocp.soft``, relative to its row's bound; None: all zero)."""
    if ocp.soft is None:
        return solved, False, np.zeros(0)
    rel = np.zeros(ocp.soft.n) if slack is None else np.ravel(slack)
    soft = bool(np.max(rel, initial=0.0) > tol)
    return solved and not soft, solved and soft, rel


def compile_by_default() -> bool:
    """Whether back-ends compile their functions to C unless told: ``COOPMPC_COMPILE=0`` turns it off."""
    return os.environ.get("COOPMPC_COMPILE", "1").lower() not in ("0", "false", "no", "off")


class BackendOptions(BaseModel):
    """Options every back-end has; subclasses add their own. Unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")

    compile: bool = Field(
        default_factory=compile_by_default,
        description="generate and compile the solver's functions to C (cached); default from COOPMPC_COMPILE",
    )
    wait_for_compiler: bool = Field(
        False,
        description="with compile, on a cache miss: false starts in CasADi's virtual machine while the "
        "compiler runs in the background and takes the compiled code once it is ready; true waits for it",
    )
    slack_tol: float = Field(
        1e-6, gt=0, description="largest slack (relative to its bound) of a solve reported as a success"
    )


class Backend(Protocol):
    """What the controller needs of a solver, and how one is made."""

    name: str
    Options: ClassVar[type[BackendOptions]]
    options: dict[str, Any]

    def __init__(self, ocp: OptimalControlProblem, options: dict[str, Any], time_limit: float | None) -> None:
        """Build (and compile) once for the OCP; ``options`` are validated by ``Options``."""
        ...

    def solve(self, x0: np.ndarray, w_guess: np.ndarray, lam_guess: np.ndarray | None) -> Solution:
        """Solve the OCP from the measured state x0 with a warm start."""
        ...


def prebuild(backend: Backend) -> None:
    """Build (and compile) now whatever the back-end would build at the first sample needing
    it (its optional ``prebuild()``, e.g. ``rti``'s IPOPT rescue), and wait for what it compiles
    in the background: before a campaign's cases. IPOPT's exact-Hessian retry is left to the
    first case that needs it: its Hessian is 15-51 MB of C even for one interval (2-23 min of
    compiling), which a campaign whose solves all succeed should not pay."""
    build_rest = getattr(backend, "prebuild", None)
    rest = build_rest() if build_rest is not None else None
    for part in (backend, rest):
        wait = getattr(part, "wait_for_compiler", None)
        if wait is not None:
            wait()


def compiling(backend: Backend) -> bool:
    """Whether the back-end still runs some function in CasADi's virtual machine while its
    compiled code is being built (``wait_for_compiler: false``)."""
    still = getattr(backend, "compiling", None)
    return bool(still()) if still is not None else False


BACKENDS: dict[str, type[Backend]] = {}


class SolverOptionsError(ValueError):
    """Solver options were rejected; the message names the option and the fix."""


def validate_options(name: str, options: dict[str, Any]) -> BackendOptions:
    """The named back-end's options, validated; :class:`SolverOptionsError` names what is wrong."""
    if name not in BACKENDS:
        close = difflib.get_close_matches(name, BACKENDS, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise SolverOptionsError(f"unknown solver '{name}'{hint}; available: {sorted(BACKENDS)}")
    model = BACKENDS[name].Options
    try:
        return model.model_validate(options)
    except ValidationError as e:
        lines, unknown = [], {}
        for err in e.errors():
            key = ".".join(str(p) for p in err["loc"])
            if err["type"] != "extra_forbidden":
                lines.append(f"{key}: {err['msg']}")
                continue
            fields = list(model.model_fields)
            if len(err["loc"]) > 1:  # a nested model (hpipm.x): its own fields
                sub = model.model_fields.get(str(err["loc"][0]))
                fields = list(getattr(getattr(sub, "annotation", None), "model_fields", {}))
            close = difflib.get_close_matches(str(err["loc"][-1]), fields, n=1)
            if close:
                lines.append(f"{key}: not an option of {name}; did you mean '{close[0]}'?")
            else:
                unknown.setdefault(tuple(fields), []).append(key)
        for fields, keys in unknown.items():
            what = "not an option" if len(keys) == 1 else "not options"
            lines.append(f"{', '.join(keys)}: {what} of {name} (its options: {', '.join(fields)})")
        raise SolverOptionsError(f"{name} solver options: " + "; ".join(lines)) from None


def register(name: str) -> Callable:
    """Class decorator adding a back-end (a class with the :class:`Backend` protocol) to :data:`BACKENDS`."""

    def wrap(cls):
        BACKENDS[name] = cls
        return cls

    return wrap


def make_backend(
    name: str,
    ocp: OptimalControlProblem,
    options: dict[str, Any] | None = None,
    time_limit: float | None = None,
) -> Backend:
    """Build the named back-end for an OCP (its options validated first)."""
    checked = validate_options(name, options or {})
    start = time.perf_counter()
    log.info(
        "setting up the %s solver: %d intervals, %s",
        name,
        ocp.config.intervals,
        "compiling its functions to C (or loading them from the cache)"
        if checked.compile
        else "not compiled",
    )
    backend = BACKENDS[name](ocp, options or {}, time_limit)
    log.info("the %s solver is ready (%.1f s)", name, time.perf_counter() - start)
    return backend


from coopmpc.solvers import nlp as _nlp  # noqa: E402,F401  (registers ipopt and fatrop)
from coopmpc.solvers import sqp as _sqp  # noqa: E402,F401  (registers sqp and rti)
