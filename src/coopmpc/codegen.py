"""Compile CasADi functions to C once and reuse the shared library across runs.

Real-time NMPC tools (acados, ACADO, the CasADi ``jit`` option) do not evaluate model functions in
CasADi's virtual machine: they generate C code, compile it and call native code.  This module does the
same for any :class:`casadi.Function`, with an on-disk cache so a problem is compiled only once::

    from coopmpc.codegen import compile_function

    f_fast = compile_function(system.f)      # same name, inputs and outputs as system.f
    xdot = f_fast(x0, u0)

How it works
------------
1. The C source of ``fn`` is generated in memory with :class:`casadi.CodeGenerator`.
2. The library name is the SHA-256 of that source plus the compiler command, the compiler flags and the
   machine architecture.  The source embeds every number and every operation of the function, so the same
   problem rebuilt from scratch (even in another process) gives the same name and reuses the library, while
   any change of the problem (a different function, a changed constant) gives a new name and a new compile.
   A cache hit therefore still generates the source in memory (milliseconds to a few tens of milliseconds)
   but never runs the compiler.
3. On a miss the source is compiled with the system C compiler into a temporary file in the cache folder
   and moved into place with :func:`os.replace`, so a concurrent process never loads a half-written library.
   Processes that miss the same library at once (a campaign's workers, parallel runs) take turns on a lock
   file next to it (POSIX ``flock``; without it, as on Windows, each compiles): one compiles, the others
   wait and load its library (a ``"hit"``), instead of each running the same compiler.
4. The library is loaded with :func:`casadi.external`.

Cache folder: ``cache_dir`` if given, else ``$COOPMPC_CACHE`` if set, else ``~/.cache/coopmpc``.  Entries
are never overwritten or modified once written (their content is fixed by their name), so the folder can be
deleted at any time to reclaim space.  Next to each library, ``<library>.sha256`` records its size and
SHA-256 when it was compiled; a hit reads the library as bytes and checks both before it is loaded (a
truncated library, as a full disk or a killed copy leaves it, would kill the process with SIGBUS when
mapped), and a library that fails the check, or has no record, is rebuilt with a :class:`CacheWarning`.
Concurrent processes (parallel runs, a campaign's workers) share the folder safely: every file is written
to a temporary name and moved into place atomically.

Compiler: ``$CC`` if set (it may carry arguments, e.g. ``CC="ccache gcc"``), else ``cc``, else ``gcc``.  The
flags ``-fPIC -shared`` (and ``-lm``) are always added; ``flags`` only chooses optimisation and extra
options.  The default is ``-O3``; ``-march=native`` is deliberately not the default because the hash does
not identify the CPU, so a cache folder shared between machines (e.g. a network home) could hand a library
with unsupported instructions to an older CPU, and because it enables fused multiply-add, which changes
results in the last bits (about 1e-13 relative to the virtual machine).  Large functions compile noticeably
faster with ``-O1`` at about the same speed, so sources above ``LARGE_SOURCE_MB`` (4 MB) get ``-O1`` when
the default flags are asked for.

If no compiler is found, or generating or compiling fails, or the source is larger than
``$COOPMPC_COMPILE_MAX_MB`` (default 40 MB: at ``-O1`` gcc takes 7-27 s per MB, more the larger the
source, and 0.1 GB of memory per MB), a :class:`CompileWarning` is emitted and the original ``fn``
is returned, so the caller still runs (in CasADi's virtual machine, just slower). A function whose
instructions alone bound its source above the limit (:func:`least_source_megabytes`) is not even
generated, nor looked up in the cache (a library compiled under a raised limit is found only under
that limit): a large team's exact Hessian of the Lagrangian is 570-700 MB of C, a minute and a half
of generating to throw away.

Derivatives
-----------
A function loaded with :func:`casadi.external` has derivatives only if the library contains them.  With
``with_derivatives=True`` the first-order derivatives ``fn.forward(1)``, ``fn.reverse(1)`` and
``fn.jacobian()`` are generated into the same library (under the names ``fwd1_<name>``, ``adj1_<name>``
and ``jac_<name>`` that :func:`casadi.external` looks up), so ``.jacobian()``, ``.forward(1)``,
``.reverse(1)`` and first-order AD through the function (e.g. inside an ``MX`` graph) work and run
natively.  Second and higher derivatives (a Hessian, a solver's exact Hessian of the Lagrangian) are *not*
available from the compiled function: callers that need them must build the derivative function they need
from the symbolic original and compile it explicitly, e.g. ``compile_function(fn.jacobian())`` or a
``casadi.Function`` of ``casadi.hessian(...)``.  Without ``with_derivatives`` the compiled function has no
derivatives at all (``.jacobian()`` raises), which keeps compile time minimal for functions that are only
evaluated.

Status reporting
----------------
:func:`compile_function_info` returns a :class:`CompileResult` telling whether the call was a cache
``"hit"``, a fresh ``"compiled"`` library or a ``"fallback"`` to the original function, with the library
path, the hash and the compile time.  :func:`compile_function` is the same call returning only the function.
There is no module-level state. Every compile is logged on the ``coopmpc.codegen`` logger
(INFO: the function, the size of its C source and the compiler before, the time after, and a wait
for another process compiling it (``"waiting"``) with the hit it ends in; DEBUG: a cache hit);
each record carries ``coopmpc_compile`` (the status) and ``coopmpc_function`` (the
name), so a caller can count compiles (a campaign checks that its cases compiled nothing).
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import threading
import time
import uuid
import warnings
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

try:
    import fcntl  # POSIX: processes sharing the cache take turns per library
except ImportError:  # pragma: no cover - Windows: each compiles its own (the replace is atomic)
    fcntl = None

from coopmpc.files import PENDING, write_text_atomic

__all__ = [
    "DEFAULT_FLAGS",
    "BackgroundCompile",
    "CacheStatus",
    "CacheWarning",
    "CompileResult",
    "CompileWarning",
    "compile_function",
    "compile_function_info",
    "compile_function_later",
    "compile_functions",
    "default_cache_dir",
    "find_compiler",
]

#: Default optimisation flags; ``-fPIC -shared`` are always added on top.
DEFAULT_FLAGS: tuple[str, ...] = ("-O3",)
#: With the default flags, sources above this size (MB) are compiled with ``LARGE_SOURCE_FLAGS``:
#: gcc -O3 on a 5 MB source took 190 s against 96 s at -O1, and needs GBs of memory beyond.
LARGE_SOURCE_MB = 4.0
LARGE_SOURCE_FLAGS: tuple[str, ...] = ("-O1",)

_REQUIRED_FLAGS: tuple[str, ...] = ("-fPIC", "-shared")
_LIBS: tuple[str, ...] = ("-lm",)
_FALLBACK_COMPILERS: tuple[str, ...] = ("cc", "gcc")
_LIB_SUFFIX = ".dll" if sys.platform == "win32" else ".so"

CacheStatus = Literal["hit", "compiled", "fallback"]

log = logging.getLogger(__name__)


def _log(level: int, status: str, name: str, message: str, *args: object) -> None:
    log.log(level, message, *args, extra={"coopmpc_compile": status, "coopmpc_function": name})


class CompileWarning(UserWarning):
    """A function could not be compiled; the original (virtual-machine) function is used instead."""


class CacheWarning(UserWarning):
    """A cached library was damaged (truncated, altered) or unverifiable and is rebuilt."""


def _record(library: Path) -> Path:
    """The file next to a library holding its size and SHA-256, written when it was compiled."""
    return library.with_name(library.name + ".sha256")


def _checksum(path: Path) -> tuple[int, str]:
    data = path.read_bytes()
    return len(data), hashlib.sha256(data).hexdigest()


def _damage(library: Path) -> str | None:
    """Why a cached library must not be loaded (None: it is as written). Read as bytes, never
    mapped: a truncated shared library mapped by the loader kills the process with SIGBUS."""
    try:
        recorded = _record(library).read_text().split()
        size, checksum = int(recorded[0]), recorded[1]
    except (OSError, ValueError, IndexError):
        return "no checksum recorded"
    try:
        actual = library.stat().st_size
        if actual != size:
            return f"{actual} bytes, {size} written"
        if _checksum(library)[1] != checksum:
            return "its checksum differs from the one written"
    except OSError as e:
        return f"unreadable: {e.strerror}"
    return None


@dataclass(frozen=True)
class CompileResult:
    """Outcome of :func:`compile_function_info`.

    Attributes:
        function: The compiled function (a CasADi ``External``), or the original function on fallback.
        status: ``"hit"`` (library found in the cache, no compiler run), ``"compiled"`` (library built by
            this call) or ``"fallback"`` (compilation impossible or failed; ``function`` is the original).
        library: Path of the shared library, ``None`` on fallback.
        digest: SHA-256 hex digest naming the library, ``None`` if it could not be computed.
        compile_seconds: Wall time spent running the compiler (0.0 on a hit or fallback).
    """

    function: ca.Function
    status: CacheStatus
    library: Path | None
    digest: str | None
    compile_seconds: float = 0.0


def default_cache_dir() -> Path:
    """Return the cache folder used when none is given: ``$COOPMPC_CACHE``, else ``~/.cache/coopmpc``."""
    env = os.environ.get("COOPMPC_CACHE")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "coopmpc"


def find_compiler() -> str | None:
    """Return the C compiler command to use, or ``None`` if none is found.

    ``$CC`` is used if set and non-empty (its first word resolved on ``PATH``; further words, as in
    ``CC="ccache gcc"``, are kept).  An explicitly set ``$CC`` that cannot be found gives ``None`` rather
    than silently using another compiler.  Otherwise ``cc`` then ``gcc`` are looked up on ``PATH``.
    """
    cc_env = os.environ.get("CC", "").strip()
    if cc_env:
        words = shlex.split(cc_env)
        exe = shutil.which(words[0])
        return shlex.join([exe, *words[1:]]) if exe else None
    for name in _FALLBACK_COMPILERS:
        exe = shutil.which(name)
        if exe:
            return exe
    return None


def _compiler_description() -> str:
    cc_env = os.environ.get("CC", "").strip()
    return f"$CC={cc_env!r}" if cc_env else " or ".join(repr(c) for c in _FALLBACK_COMPILERS)


def _warn(message: str) -> None:
    # stacklevel 4 points at the user's line: _warn -> _compile -> compile_function[_info] -> caller.
    warnings.warn(
        f"{message}; falling back to CasADi's virtual machine (slower).", CompileWarning, stacklevel=4
    )


def _generate_source(fn: ca.Function, with_derivatives: bool) -> str:
    # The generator name sets the C symbol prefix of internal helpers; keep it fixed so the source (hence
    # the hash) depends only on the function.
    cg = ca.CodeGenerator(f"coopmpc_{fn.name()}", {"with_header": False})
    cg.add(fn)
    if with_derivatives:
        for deriv in (fn.forward(1), fn.reverse(1), fn.jacobian()):
            cg.add(deriv)
    return cg.dump()


#: fewest bytes of C that CasADi writes per instruction of a function: ``  a1=3.;`` and its line
#: break (a constant); its sources have 24-27 on average (paper-1's and paper-2's exact Hessians
#: 24-25, ground-4-3d's 27 over 20.8 M instructions)
MIN_SOURCE_BYTES_PER_INSTRUCTION = 9


def _instructions(fn: ca.Function, seen: set[str]) -> int:
    """Instructions of ``fn`` and of every function it calls, each called function counted
    once (its C body is written once); ``seen``: the names counted so far. Two functions of
    one name count once, and functions that are neither SX nor MX (a map, an external) not
    at all: an undercount, so the bound stays a lower one."""
    if fn.name() in seen or not (fn.is_a("SXFunction") or fn.is_a("MXFunction")):
        return 0
    seen.add(fn.name())
    total = fn.n_instructions()
    if fn.is_a("MXFunction"):
        for k in range(total):
            if fn.instruction_id(k) == ca.OP_CALL:
                total += _instructions(fn.instruction_MX(k).which_function(), seen)
    return total


def least_source_megabytes(fn: ca.Function) -> float:
    """A lower bound of the size of ``fn``'s C source (MB), from its instructions, without
    generating it: generating takes a minute per 500 MB (a large team's exact Hessian)."""
    return _instructions(fn, set()) * MIN_SOURCE_BYTES_PER_INSTRUCTION / 1e6


def _too_large(name: str, megabytes: float, limit: float, bounded: bool) -> None:
    how = "at least " if bounded else ""
    why = "bounded from its instructions, not generated; " if bounded else ""
    _warn(
        f"not compiling CasADi function {name!r}: its C source is {how}{megabytes:.3g} MB, above the limit "
        f"of {limit:g} MB ({why}gcc at -O1 needs 7-27 s and 0.1 GB of memory per MB); CasADi's "
        "virtual machine evaluates it instead. Set COOPMPC_COMPILE_MAX_MB above it to compile it anyway "
        "(and keep it set in the runs that are to use the compiled code)"
    )


def _digest(source: str, command: Sequence[str]) -> str:
    h = hashlib.sha256()
    for part in (source, "\0".join(command), platform.machine(), sys.platform):
        h.update(part.encode())
        h.update(b"\0\0")
    return h.hexdigest()


def max_source_megabytes() -> float:
    """Largest C source compiled (``$COOPMPC_COMPILE_MAX_MB``, default 40 MB); larger ones stay in the VM."""
    return float(os.environ.get("COOPMPC_COMPILE_MAX_MB", "40"))


@dataclass(frozen=True)
class _Job:
    """What compiling one function takes: its source, the command and where the library goes."""

    fn: ca.Function
    source: str
    command: list[str]
    digest: str
    library: Path
    seen: tuple[int, int] | None = None  # the unusable library found (inode, mtime), None: none


def _identity(library: Path) -> tuple[int, int] | None:
    """(inode, modification time) of a library file, None if there is none: a library put in
    place by another process (os.replace) has a new one."""
    try:
        st = library.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def _locate(
    fn: ca.Function, cache_dir: Path | str | None, flags: Sequence[str], with_derivatives: bool
) -> _Job | CompileResult:
    """The cache hit, a fallback (no compiler, no source, too large), or the job to compile."""
    name = fn.name()
    compiler = find_compiler()
    if compiler is None:
        _warn(
            f"cannot compile CasADi function {name!r}: no C compiler found (looked for "
            f"{_compiler_description()}); install gcc (e.g. `apt-get install gcc`) or set CC to a C compiler"
        )
        return CompileResult(fn, "fallback", None, None)

    limit = max_source_megabytes()
    least = least_source_megabytes(fn)
    if least > limit:  # not even generated
        _too_large(name, least, limit, bounded=True)
        return CompileResult(fn, "fallback", None, None)
    try:
        source = _generate_source(fn, with_derivatives)
    except RuntimeError as exc:
        _warn(f"cannot generate C code for CasADi function {name!r}: {exc}")
        return CompileResult(fn, "fallback", None, None)

    if tuple(flags) == DEFAULT_FLAGS and len(source) > LARGE_SOURCE_MB * 1e6:
        flags = LARGE_SOURCE_FLAGS
    command = [*shlex.split(compiler), *flags, *_REQUIRED_FLAGS]
    digest = _digest(source, command)
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    library = folder / f"{name}-{digest}{_LIB_SUFFIX}"

    if library.exists():
        damage = _damage(library)
        if damage is None:
            try:
                hit = CompileResult(ca.external(name, str(library)), "hit", library, digest)
                _log(logging.DEBUG, "hit", name, "%s: compiled code from the cache (%s)", name, library.name)
                return hit
            except RuntimeError:
                damage = "it does not load"
        # rebuilt below (os.replace swaps it atomically; a concurrent reader keeps its mapping)
        # one line, no source line after it (the file name has no source to show)
        warnings.warn_explicit(
            f"cached library {library.name} is unusable ({damage}): rebuilding it",
            CacheWarning,
            "coopmpc-cache",
            0,
        )

    megabytes = len(source) / 1e6
    if megabytes > limit:
        _too_large(name, megabytes, limit, bounded=False)
        return CompileResult(fn, "fallback", None, digest)
    return _Job(fn, source, command, digest, library, _identity(library))


def _build(job: _Job) -> tuple[float, str | None, bool]:
    """Run the compiler of a job into its library: (seconds, None or the error, whether the
    compiler ran). Processes sharing the cache take turns per library (:func:`_turn`): one that
    waited finds the library another built meanwhile and runs no compiler. Touches no CasADi
    object, so it can run in a thread of its own."""
    start = time.perf_counter()
    try:
        job.library.parent.mkdir(parents=True, exist_ok=True)
        with _turn(job):
            now = _identity(job.library)
            if now is not None and now != job.seen and _damage(job.library) is None:
                return time.perf_counter() - start, None, False  # put in place since this one looked
            seconds, error = _run_compiler(job)
            return seconds, error, True
    except OSError as exc:
        return time.perf_counter() - start, _unwritable(job, exc), True


#: how long a process waits for another compiling the same library before it compiles too
LOCK_WAIT_SECONDS = 1800.0


@contextmanager
def _turn(job: _Job) -> Iterator[None]:
    """This process's turn at compiling a library: an exclusive lock on a file next to it
    (released by the system if its holder dies). Without one (no ``fcntl``, a file system
    without locks, a holder waited for :data:`LOCK_WAIT_SECONDS`) the compile goes ahead
    unlocked: the library is put in place atomically either way, only compiled twice."""
    if fcntl is None:
        yield
        return
    name = job.fn.name()
    with open(job.library.parent / f".{job.library.name}.lock", "a") as lock:
        deadline, logged = time.monotonic() + LOCK_WAIT_SECONDS, False
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    _log(logging.WARNING, "waiting", name, "%s: waited too long for another compile", name)
                    break
                if not logged:
                    _log(logging.INFO, "waiting", name, "%s: another process is compiling it, waiting", name)
                    logged = True
                time.sleep(0.2)
            except OSError:  # a file system without locks
                break
        yield


def _unwritable(job: _Job, exc: OSError) -> str:
    """The error of a compile that could not write into the cache."""
    return (
        f"cannot compile CasADi function {job.fn.name()!r} with {job.command[0]!r} into "
        f"{job.library.parent}: {exc}; install gcc, set CC to a working C compiler, or choose a writable "
        "cache_dir / $COOPMPC_CACHE"
    )


def _run_compiler(job: _Job) -> tuple[float, str | None]:
    """The compiler run of a job into its library: (seconds, None) or (seconds, the error)."""
    name, library, command = job.fn.name(), job.library, job.command
    folder = library.parent
    c_file = library.with_suffix(".c")
    tmp_lib = folder / f".{library.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
    PENDING.add(str(tmp_lib))
    start = time.perf_counter()
    try:
        write_text_atomic(c_file, job.source)  # kept next to the library for inspection and debugging
        megabytes = len(job.source) / 1e6
        _log(
            logging.INFO,
            "compiling",
            name,
            "compiling %s: %s of C with %s (once; then from the cache %s)",
            name,
            f"{megabytes:.1f} MB" if megabytes >= 0.1 else f"{1e3 * megabytes:.0f} kB",
            shlex.join(command),
            folder,
        )
        proc = subprocess.run(
            [*command, str(c_file), "-o", str(tmp_lib), *_LIBS], capture_output=True, text=True, check=False
        )
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip()[-2000:]
            return time.perf_counter() - start, (
                f"compiling CasADi function {name!r} with {shlex.join(command)} failed (exit code "
                f"{proc.returncode}):\n{tail}\nCheck the flags, or install gcc or set CC to a C compiler"
            )
        size, checksum = _checksum(tmp_lib)
        os.replace(tmp_lib, library)
        write_text_atomic(_record(library), f"{size} {checksum}\n")
    except OSError as exc:
        return time.perf_counter() - start, _unwritable(job, exc)
    finally:
        tmp_lib.unlink(missing_ok=True)
        PENDING.discard(str(tmp_lib))
    return time.perf_counter() - start, None


def _load(job: _Job, seconds: float, error: str | None, ran: bool = True) -> CompileResult:
    """The compiled library of a built job, loaded (or the fallback with a warning); a hit if
    another process compiled it while this one waited (``ran`` false)."""
    name = job.fn.name()
    if error is not None:
        _warn(error)
        return CompileResult(job.fn, "fallback", None, job.digest)
    try:
        compiled = ca.external(name, str(job.library))
    except RuntimeError as exc:
        _warn(f"cannot load compiled library {job.library} for CasADi function {name!r}: {exc}")
        return CompileResult(job.fn, "fallback", None, job.digest)
    if not ran:
        _log(logging.INFO, "hit", name, "%s: compiled by another process (waited %.1f s)", name, seconds)
        return CompileResult(compiled, "hit", job.library, job.digest)
    _log(logging.INFO, "compiled", name, "compiled %s in %.1f s", name, seconds)
    return CompileResult(compiled, "compiled", job.library, job.digest, seconds)


def _compile(
    fn: ca.Function, cache_dir: Path | str | None, flags: Sequence[str], with_derivatives: bool
) -> CompileResult:
    job = _locate(fn, cache_dir, flags, with_derivatives)
    if isinstance(job, CompileResult):
        return job
    return _load(job, *_build(job))


class BackgroundCompile:
    """A CasADi function being compiled in a thread of its own: called, it runs in CasADi's
    virtual machine until its library is built, then natively (the library is loaded by the
    first call after the compiler finished, in the caller's thread). See
    :func:`compile_function_later`."""

    def __init__(self, job: _Job) -> None:
        self._job = job
        self.function: ca.Function = job.fn
        self.result: CompileResult | None = None
        self._built: tuple[float, str | None, bool] | None = None
        # not a daemon: a run that ends first still leaves the library in the cache for the next
        self._thread = threading.Thread(target=self._run, name=f"compile {job.fn.name()}")
        self._thread.start()

    def _run(self) -> None:
        self._built = _build(self._job)
        with _RUNNING_LOCK:  # built: the next caller finds the library in the cache
            if _RUNNING.get(str(self._job.library)) is self:
                del _RUNNING[str(self._job.library)]

    @property
    def done(self) -> bool:
        """Whether the compiler has finished (the library may not be loaded yet)."""
        return self._built is not None

    def ready(self) -> CompileResult | None:
        """The outcome once the compiler has finished (loading the library then), else None."""
        if self.result is None and self._built is not None:
            self.result = _load(self._job, *self._built)
            self.function = self.result.function
        return self.result

    def wait(self) -> CompileResult:
        """Wait for the compiler; the outcome."""
        self._thread.join()
        result = self.ready()
        assert result is not None
        return result

    def __call__(self, *args: object, **kwargs: object) -> object:
        if self.result is None and self._built is not None:
            self.ready()
        return self.function(*args, **kwargs)


def still_compiling(functions: Iterable[object]) -> bool:
    """Whether any of these functions is a :class:`BackgroundCompile` whose compiler has not
    finished (loading the libraries of those that have)."""
    return any(isinstance(f, BackgroundCompile) and f.ready() is None for f in functions)


def wait_for_compiler(functions: Iterable[object]) -> None:
    """Wait for the compilers of these functions (those compiled in the background)."""
    for f in functions:
        if isinstance(f, BackgroundCompile):
            f.wait()


def resolved(f: ca.Function | BackgroundCompile) -> ca.Function:
    """The CasADi function to use now: a background compile's current one, or ``f`` itself."""
    return f.function if isinstance(f, BackgroundCompile) else f


class NumpyCall:
    """A CasADi function (or a :class:`BackgroundCompile`) evaluated on NumPy arrays through
    its input and output buffers (:meth:`casadi.Function.buffer`): no conversion to and from
    DM, which costs more than the evaluation itself for a linearisation of a few thousand
    nonzeros (0.49 ms to densify paper-1's constraint Jacobian from a DM, 8 us from its
    buffer). Called with the function's inputs as arrays; returns its outputs as new arrays,
    the column vectors flat and the matrices dense (a matrix input is taken dense, of the
    input's shape)."""

    def __init__(self, f: ca.Function | BackgroundCompile) -> None:
        self.f = f
        self._fn: ca.Function | None = None

    def __getstate__(self) -> dict:
        return {"f": self.f}  # the buffers are made again at the first call

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["f"])

    def _setup(self, fn: ca.Function) -> None:
        self._buffer, self._eval = fn.buffer()
        self._out = [np.zeros(fn.sparsity_out(i).nnz()) for i in range(fn.n_out())]
        for i, out in enumerate(self._out):
            self._buffer.set_res(i, memoryview(out))
        self._dense = []
        for i in range(fn.n_out()):
            sp = fn.sparsity_out(i)
            rows, cols = sp.get_triplet()
            matrix = sp.size2() > 1
            self._dense.append((sp.shape, np.array(rows, int), np.array(cols, int)) if matrix else None)
        self._fn = fn

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if isinstance(self.f, BackgroundCompile):
            self.f.ready()  # the compiled library once the compiler has finished
        fn = resolved(self.f)
        if fn is not self._fn:
            self._setup(fn)
        # alive through the call; a matrix input column by column, as CasADi stores it (dense)
        held = [np.ravel(np.asarray(a, dtype=float), order="F") for a in args]
        for i, a in enumerate(held):
            self._buffer.set_arg(i, memoryview(a))
        self._eval()
        outs = []
        for out, dense in zip(self._out, self._dense, strict=True):
            if dense is None:
                outs.append(out.copy())
            else:
                shape, rows, cols = dense
                full = np.zeros(shape)
                full[rows, cols] = out
                outs.append(full)
        return outs


#: the background compiles of this process by library, so that the same function asked for
#: twice (the error margin's and the brake's stop interval) is compiled once
_RUNNING: dict[str, BackgroundCompile] = {}
_RUNNING_LOCK = threading.Lock()


def compile_function_later(
    fn: ca.Function,
    cache_dir: Path | str | None = None,
    flags: Sequence[str] = DEFAULT_FLAGS,
    with_derivatives: bool = False,
) -> ca.Function | BackgroundCompile:
    """``fn`` compiled, without waiting for the compiler: from the cache if it is there (or
    ``fn`` itself where nothing can be compiled, with the warning), otherwise a
    :class:`BackgroundCompile` that evaluates ``fn`` in CasADi's virtual machine while the
    compiler runs in a thread, and the compiled code from then on."""
    job = _locate(fn, cache_dir, flags, with_derivatives)
    if isinstance(job, CompileResult):
        return job.function
    with _RUNNING_LOCK:  # one compiler per library: a second caller shares the first's
        running = _RUNNING.get(str(job.library))
        if running is None:
            running = _RUNNING[str(job.library)] = BackgroundCompile(job)
    return running


def compile_functions(
    functions: Sequence[ca.Function], wait: bool, cache_dir: Path | str | None = None
) -> list[ca.Function | BackgroundCompile]:
    """Several functions compiled at once, a compiler of its own for each one missing from the
    cache (in threads): with ``wait`` the compiled functions once every compiler finished,
    otherwise what :func:`compile_function_later` gives for each."""
    later = [compile_function_later(fn, cache_dir) for fn in functions]
    if not wait:
        return later
    return [fn.wait().function if isinstance(fn, BackgroundCompile) else fn for fn in later]


def compile_function_info(
    fn: ca.Function,
    cache_dir: Path | str | None = None,
    flags: Sequence[str] = DEFAULT_FLAGS,
    with_derivatives: bool = False,
) -> CompileResult:
    """Compile ``fn`` to a shared library (or reuse the cached one) and load it.

    Args:
        fn: Any code-generatable CasADi function (SX or MX).
        cache_dir: Folder of the library cache; default :func:`default_cache_dir`.  Created if missing.
        flags: Compiler flags besides the always-added ``-fPIC -shared``; default ``("-O3",)``, or
            ``("-O1",)`` for a source above ``LARGE_SOURCE_MB``.
        with_derivatives: Also compile first-order forward, reverse and Jacobian functions so the result
            supports first-order AD (see the module docstring; higher orders are never available).

    Returns:
        A :class:`CompileResult`; ``result.function`` has the same name, inputs and outputs as ``fn``.
        On ``"fallback"`` a :class:`CompileWarning` has been emitted and ``result.function is fn``.
    """
    return _compile(fn, cache_dir, flags, with_derivatives)


def compile_function(
    fn: ca.Function,
    cache_dir: Path | str | None = None,
    flags: Sequence[str] = DEFAULT_FLAGS,
    with_derivatives: bool = False,
) -> ca.Function:
    """Return ``fn`` compiled to native code (cached); see :func:`compile_function_info` for arguments.

    The result has the same name, inputs and outputs as ``fn``.  If compiling is impossible a
    :class:`CompileWarning` is emitted and ``fn`` itself is returned.
    """
    return _compile(fn, cache_dir, flags, with_derivatives).function
