"""Compiling CasADi functions to cached shared libraries (coopmpc.codegen).

1. A compiled function keeps the name, inputs and outputs of the original and gives the same numbers
   (to 1e-12), for a function and for its Jacobian; with_derivatives=True makes first-order AD of the
   compiled function native and exact, without it the compiled function has no derivatives.
2. The cache: the same function rebuilt from scratch is a "hit" without running the compiler (also in a
   new process); a changed constant, other flags or with_derivatives give a new hash and a compile.
3. A missing compiler or a failing compile gives a CompileWarning and the original function, which
   still evaluates; find_compiler honours CC.
All tests use tmp_path as the cache folder.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from coopmpc import codegen
from coopmpc.codegen import CompileWarning, compile_function, compile_function_info, find_compiler

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler available")

X0 = np.array([0.3, -1.2, 2.0])
P0 = np.array([0.7, -0.4])


def make_function(c: float = 2.0, name: str = "g") -> ca.Function:
    """A small SX function with trigonometry, a matrix product and two outputs, built from scratch."""
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 2)
    a = ca.DM([[1.0, c, 0.0], [0.0, 1.0, -0.5], [3.0, 0.0, 1.0]])
    y = ca.mtimes(a, ca.sin(x) * ca.cos(p[0])) + ca.vertcat(x[1] * x[2], p[1] ** 2, ca.exp(-x[0]))
    z = ca.mtimes([x.T, a, x]) * p[1] + ca.atan2(x[0], p[0])
    return ca.Function(name, [x, p], [y, z], ["x", "p"], ["y", "z"])


def assert_same(f: ca.Function, g: ca.Function, *args) -> None:
    out_f, out_g = f(*args), g(*args)
    if not isinstance(out_f, tuple):
        out_f, out_g = (out_f,), (out_g,)
    for a, b in zip(out_f, out_g, strict=True):
        np.testing.assert_allclose(np.array(b), np.array(a), rtol=1e-12, atol=1e-12)


def no_compiler_run(*args, **kwargs):
    raise AssertionError(f"the compiler must not run on a cache hit: {args}")


@needs_compiler
def test_compiled_matches_original(tmp_path: Path) -> None:
    f = make_function()
    res = compile_function_info(f, cache_dir=tmp_path)
    assert res.status == "compiled" and res.function.is_a("External")
    assert res.library is not None and res.library.is_file() and res.library.parent == tmp_path
    assert res.digest is not None and res.digest in res.library.name and res.compile_seconds > 0
    g = res.function
    assert g.name() == f.name()
    assert g.name_in() == f.name_in() and g.name_out() == f.name_out()
    for i in range(f.n_in()):
        assert g.sparsity_in(i) == f.sparsity_in(i)
    for i in range(f.n_out()):
        assert g.sparsity_out(i) == f.sparsity_out(i)
    assert_same(f, g, X0, P0)
    assert_same(f, g, -2 * X0, 3 * P0)
    # Named-argument calls work like on the original.
    np.testing.assert_allclose(g(x=X0, p=P0)["z"], f(x=X0, p=P0)["z"], rtol=1e-12, atol=1e-12)
    # No leftover temporary files.
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]

    # The Jacobian of f (a sparse output), compiled as a function of its own.
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    y, z = f(x, p)
    jac = ca.Function("jac_g", [x, p], [ca.jacobian(ca.vertcat(y, z), ca.vertcat(x, p))])
    jac_c = compile_function(jac, cache_dir=tmp_path)
    assert jac_c.is_a("External") and jac_c.sparsity_out(0) == jac.sparsity_out(0)
    assert_same(jac, jac_c, X0, P0)


@needs_compiler
def test_with_derivatives(tmp_path: Path) -> None:
    f = make_function()
    plain = compile_function(f, cache_dir=tmp_path)
    with pytest.raises(RuntimeError, match="Derivatives cannot be calculated"):
        plain.jacobian()

    res = compile_function_info(f, cache_dir=tmp_path, with_derivatives=True)
    assert res.status == "compiled"  # the derivatives change the source, hence the hash
    g = res.function
    jac_g = g.jacobian()
    assert jac_g.is_a("External")  # the compiled jac_g from the library, not a VM construction
    assert_same(f.jacobian(), jac_g, X0, P0, 0, 0)
    seeds = (np.array([1.0, -2.0, 0.5]), np.array([0.3, 1.0]))
    assert_same(f.forward(1), g.forward(1), X0, P0, 0, 0, *seeds)
    assert_same(f.reverse(1), g.reverse(1), X0, P0, 0, 0, np.array([0.2, -1.0, 4.0]), 1.5)
    # First-order AD through the compiled function inside an MX graph.
    xm = ca.MX.sym("x", 3)
    grad = ca.Function("grad", [xm], [ca.gradient(g(xm, P0)[1], xm)])
    grad_ref = ca.Function("grad", [xm], [ca.gradient(f(xm, P0)[1], xm)])
    assert_same(grad_ref, grad, X0)


@needs_compiler
def test_cache_hit_and_invalidation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = compile_function_info(make_function(), cache_dir=tmp_path)
    assert first.status == "compiled"

    # The same problem rebuilt from scratch: same hash, loaded without running the compiler.
    monkeypatch.setattr(codegen.subprocess, "run", no_compiler_run)
    again = compile_function_info(make_function(), cache_dir=tmp_path)
    assert again.status == "hit" and again.compile_seconds == 0.0
    assert again.digest == first.digest and again.library == first.library
    assert_same(make_function(), again.function, X0, P0)
    monkeypatch.undo()

    # A changed constant is a different problem: new hash, new compile, new numbers.
    changed = compile_function_info(make_function(c=2.5), cache_dir=tmp_path)
    assert changed.status == "compiled" and changed.digest != first.digest
    assert_same(make_function(c=2.5), changed.function, X0, P0)
    assert not np.allclose(np.array(changed.function(X0, P0)[0]), np.array(first.function(X0, P0)[0]))
    # So are other compiler flags (the hash covers compiler and flags, checked without compiling).
    monkeypatch.setattr(codegen.subprocess, "run", lambda *a, **k: subprocess.CompletedProcess(a, 1, "", "x"))
    with pytest.warns(CompileWarning):
        other = compile_function_info(make_function(), cache_dir=tmp_path, flags=("-O1",))
    assert other.status == "fallback" and other.digest not in (None, first.digest)
    monkeypatch.undo()
    # Both libraries stay side by side; the first is still a hit.
    assert compile_function_info(make_function(), cache_dir=tmp_path).status == "hit"
    assert len(list(tmp_path.glob("g-*.so"))) == 2


@needs_compiler
def test_cache_hit_in_new_process(tmp_path: Path) -> None:
    assert compile_function_info(make_function(), cache_dir=tmp_path).status == "compiled"
    script = (
        "import sys; sys.path.insert(0, sys.argv[2])\n"
        "from test_codegen import make_function\n"
        "from coopmpc.codegen import compile_function_info\n"
        "print(compile_function_info(make_function(), cache_dir=sys.argv[1]).status)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "COOPMPC_CACHE"}
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path), str(Path(__file__).parent)],
        capture_output=True, text=True, check=True, env=env, timeout=60,
    )  # fmt: skip
    assert out.stdout.strip() == "hit"


def test_missing_compiler_falls_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    empty = tmp_path / "empty-bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    monkeypatch.delenv("CC", raising=False)
    assert find_compiler() is None
    f = make_function()
    with pytest.warns(CompileWarning, match=r"no C compiler found.*'cc' or 'gcc'.*install gcc.*set CC"):
        res = compile_function_info(f, cache_dir=tmp_path / "cache")
    assert res.status == "fallback" and res.function is f and res.library is None
    assert_same(make_function(), res.function, X0, P0)

    # An explicit CC that does not exist is named in the warning (and not silently replaced).
    monkeypatch.setenv("CC", "no-such-cc-4711")
    assert find_compiler() is None
    with pytest.warns(CompileWarning, match="no-such-cc-4711"):
        g = compile_function(f, cache_dir=tmp_path / "cache")
    assert g is f
    assert not (tmp_path / "cache").exists()


def calling_function(twice: bool = True) -> ca.Function:
    """An MX function that calls make_function's (twice, or once) and a derivative of it."""
    g = make_function()
    x, p = ca.MX.sym("x", 3), ca.MX.sym("p", 2)
    y, z = g(x, p)
    if twice:
        y2, z = g(2 * x, p)
        y = y + y2
    return ca.Function("calls", [x, p], [y * z, ca.jacobian(y, x)])


def mapping_function() -> ca.Function:
    """An MX function that calls a map of make_function's (CasADi generates it, but a map
    has no instructions to count)."""
    x, p = ca.MX.sym("x", 3, 4), ca.MX.sym("p", 2)
    y, z = make_function().map(4)(x, p)
    return ca.Function("mapping", [x, p], [ca.sin(y), z])


def long_function() -> ca.Function:
    """An SX function of 100,000 instructions: its source is mostly instructions, not preamble."""
    x = ca.SX.sym("x", 3)
    y = x
    for k in range(10_000):
        y = ca.sin(y[[1, 2, 0]]) * (1.0 + 1e-4 * k) + x
    return ca.Function("long", [x], [y])


@pytest.mark.parametrize(
    "fn",
    [make_function, calling_function, mapping_function, long_function],
    ids=["sx", "mx-calls", "mx-map", "long"],
)
def test_least_source_megabytes_bounds_the_generated_source(fn) -> None:
    """The bound from the instructions is below the generated source's size, and, where the
    instructions make the source, not far below."""
    f = fn()
    source = len(codegen._generate_source(f, False)) / 1e6
    least = codegen.least_source_megabytes(f)
    assert 0 < least <= source
    if fn is long_function:
        assert least > 0.3 * source


def test_least_source_megabytes_counts_a_function_called_twice_once() -> None:
    """Its C body is written once: calling it a second time adds the caller's instructions
    for the call, not the function's."""
    once, twice = calling_function(twice=False), calling_function(twice=True)
    per_instruction = codegen.MIN_SOURCE_BYTES_PER_INSTRUCTION / 1e6
    added = codegen.least_source_megabytes(twice) - codegen.least_source_megabytes(once)
    assert added <= (twice.n_instructions() - once.n_instructions()) * per_instruction + 1e-12
    assert added < make_function().n_instructions() * per_instruction


def not_generated(*args, **kwargs):
    raise AssertionError(f"no source may be generated for a function surely above the limit: {args}")


@needs_compiler
@pytest.mark.parametrize("bounded", [True, False], ids=["by-instructions", "generated"])
def test_source_above_the_size_limit_stays_in_the_vm(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, bounded: bool
) -> None:
    """Above the limit by its instructions' bound, a function is not even generated; above it
    by its generated source (the bound below the limit), it is generated, not compiled."""
    f = make_function()
    least = codegen.least_source_megabytes(f)
    monkeypatch.setenv("COOPMPC_COMPILE_MAX_MB", str(least / 2 if bounded else least * 1.01))
    if bounded:
        monkeypatch.setattr(codegen, "_generate_source", not_generated)
    monkeypatch.setattr(codegen, "_run_compiler", no_compiler_run)
    size = ("at least " if bounded else "") + "[0-9.e-]+ MB"
    with pytest.warns(CompileWarning, match=rf"C source is {size}, above the limit.*COOPMPC_COMPILE_MAX_MB"):
        res = compile_function_info(f, cache_dir=tmp_path)
    assert res.status == "fallback" and res.function is f
    assert not list(tmp_path.glob("*.so"))


@needs_compiler
def test_failed_compile_falls_back(tmp_path: Path) -> None:
    f = make_function()
    with pytest.warns(CompileWarning, match="failed"):
        res = compile_function_info(f, cache_dir=tmp_path, flags=("-fno-such-flag-4711",))
    assert res.status == "fallback" and res.function is f
    assert_same(make_function(), res.function, X0, P0)
    assert not list(tmp_path.glob("*.so")) and not list(tmp_path.glob("*.tmp"))


def test_find_compiler_honours_cc(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    fake = tmp_path / "mycc"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.setenv("CC", "mycc -m64")
    assert find_compiler() == f"{fake} -m64"
    monkeypatch.setenv("COOPMPC_CACHE", str(tmp_path / "c"))
    assert codegen.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("COOPMPC_CACHE")
    assert codegen.default_cache_dir() == Path.home() / ".cache" / "coopmpc"


def test_no_warning_when_compiled(tmp_path: Path) -> None:
    if find_compiler() is None:
        pytest.skip("no C compiler available")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        compile_function(make_function(name="quiet"), cache_dir=tmp_path)


def _child_command(cache: Path, body: str) -> tuple[list[str], dict[str, str]]:
    """A new Python process running ``body`` with this folder's test helpers importable."""
    script = (
        "import sys, warnings; sys.path.insert(0, sys.argv[2])\n"
        "import numpy as np\n"
        "from test_codegen import X0, P0, make_function\n"
        "from coopmpc.codegen import CacheWarning, compile_function_info\n" + body
    )
    env = {k: v for k, v in os.environ.items() if k != "COOPMPC_CACHE"}
    return [sys.executable, "-c", script, str(cache), str(Path(__file__).parent)], env


def _in_child(cache: Path, body: str) -> subprocess.CompletedProcess:
    """Run ``body`` in a child process: a library damaged under a process that has it mapped would
    crash that process, not the test session."""
    cmd, env = _child_command(cache, body)
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)


@needs_compiler
@pytest.mark.parametrize("damage", ["truncated", "flipped", "record missing", "does not load"])
def test_a_damaged_cache_entry_is_rebuilt_with_a_warning(tmp_path: Path, damage: str) -> None:
    """A library truncated to half (a full disk, a killed copy) used to kill every later run with
    SIGBUS when mapped; it is now checked before loading and rebuilt, with one warning."""
    first = _in_child(
        tmp_path, "print(compile_function_info(make_function(), cache_dir=sys.argv[1]).library)"
    )
    library = Path(first.stdout.strip())
    record = library.with_name(library.name + ".sha256")
    assert first.returncode == 0 and library.exists() and record.exists(), first.stderr[-1000:]
    data = library.read_bytes()
    if damage == "truncated":
        library.write_bytes(data[: len(data) // 2])
    elif damage == "flipped":
        library.write_bytes(data[:100] + bytes([data[100] ^ 0xFF]) + data[101:])
    elif damage == "does not load":  # not a library, with a record that matches it
        library.write_bytes(b"not a shared library" * 100)
        size, checksum = codegen._checksum(library)
        record.write_text(f"{size} {checksum}\n")
    else:
        record.unlink()
    out = _in_child(
        tmp_path,
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    r = compile_function_info(make_function(), cache_dir=sys.argv[1])\n"
        "ok = np.allclose(np.array(r.function(X0, P0)[0]), np.array(make_function()(X0, P0)[0]))\n"
        "print(r.status, ok, sum(issubclass(x.category, CacheWarning) for x in w))\n"
        "print(compile_function_info(make_function(), cache_dir=sys.argv[1]).status)\n",
    )
    assert out.returncode == 0, out.stderr[-1000:]
    assert out.stdout.split() == ["compiled", "True", "1", "hit"]
    assert not list(tmp_path.glob(".*tmp"))


@needs_compiler
def test_concurrent_processes_share_one_cache_entry(tmp_path: Path) -> None:
    """Two processes compiling the same function into one cache at the same time (parallel runs,
    a campaign's workers): both load a working library, one entry results, its record matches,
    and one process ran the compiler while the other waited for its library (a hit)."""
    cmd, env = _child_command(
        tmp_path,
        "r = compile_function_info(make_function(), cache_dir=sys.argv[1])\n"
        "expected = np.array(make_function()(X0, P0)[0])\n"
        "print(r.status, np.allclose(np.array(r.function(X0, P0)[0]), expected))\n",
    )
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    assert all(o[0].split()[1] == "True" for o in outs)
    assert sorted(o[0].split()[0] for o in outs) == ["compiled", "hit"]
    libraries = list(tmp_path.glob("g-*.so"))
    assert len(libraries) == 1 and not list(tmp_path.glob(".*tmp"))
    assert codegen._damage(libraries[0]) is None


@needs_compiler
@pytest.mark.skipif(not hasattr(codegen, "fcntl") or codegen.fcntl is None, reason="no file locks")
def test_a_process_waits_for_another_compiling_the_same_library(tmp_path: Path) -> None:
    """While another process holds a library's lock (it is compiling it), a process missing the
    same library waits, says so, and loads the library the other put in place: a hit, no
    compiler run of its own."""
    import fcntl

    built = tmp_path / "elsewhere"
    reference = compile_function_info(make_function(), cache_dir=built)
    cache = tmp_path / "shared"
    cache.mkdir()
    library = cache / reference.library.name
    with open(cache / f".{library.name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # this process is "compiling" it
        cmd, env = _child_command(
            cache,
            "import logging; logging.basicConfig(level=logging.INFO)\n"
            "r = compile_function_info(make_function(), cache_dir=sys.argv[1])\n"
            "same = np.allclose(np.array(r.function(X0, P0)[0]), np.array(make_function()(X0, P0)[0]))\n"
            "print(r.status, same)\n",
        )
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        waiting = ""
        while "waiting" not in waiting:  # its log line when it finds the lock held
            line = child.stderr.readline()
            assert line, "the child ended without waiting"
            waiting += line
        assert child.poll() is None
        # the "compile" ends: the library and its record put in place, then the lock released
        shutil.copy(reference.library, library)
        shutil.copy(codegen._record(reference.library), codegen._record(library))
    out, err = child.communicate(timeout=120)
    assert child.returncode == 0, err[-1000:]
    assert out.split() == ["hit", "True"]
    assert "compiled by another process" in err and "compiling g" not in waiting + err


@needs_compiler
def test_a_function_compiled_later_runs_in_the_vm_until_its_library_is_ready(tmp_path: Path) -> None:
    """compile_function_later: a miss returns at once and evaluates in CasADi's virtual machine
    while the compiler runs in a thread, then the compiled library (same numbers); a hit is the
    compiled function itself."""
    from coopmpc.codegen import BackgroundCompile, compile_function_later

    fn = make_function()
    expected = [np.asarray(v) for v in fn(X0, P0)]
    later = compile_function_later(fn, cache_dir=tmp_path)
    assert isinstance(later, BackgroundCompile)
    # the same function asked for again while it compiles: the one compiler, shared
    assert compile_function_later(make_function(), cache_dir=tmp_path) is later
    for got, want in zip(later(X0, P0), expected, strict=True):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12, atol=1e-12)
    result = later.wait()
    assert result.status == "compiled" and later.function is result.function
    assert later.function.class_name() == "External"
    for got, want in zip(later(X0, P0), expected, strict=True):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12, atol=1e-12)
    again = compile_function_later(make_function(), cache_dir=tmp_path)
    assert not isinstance(again, BackgroundCompile) and again.class_name() == "External"


def test_functions_compiled_together_are_waited_for_or_run_in_the_vm(tmp_path: Path) -> None:
    """compile_functions: with wait, every function compiled (a compiler each, at once) with the
    same numbers; without, each a background compile, or the cached library."""
    from coopmpc.codegen import BackgroundCompile, compile_functions

    x = ca.SX.sym("x", 2)
    functions = [make_function(), ca.Function("other", [x], [ca.cos(x) * x[1]])]
    compiled = compile_functions(functions, wait=True, cache_dir=tmp_path / "a")
    for fn, got in zip(functions, compiled, strict=True):
        assert got.class_name() == "External" and got.name() == fn.name()
        assert_same(got, fn, *([X0, P0] if fn.n_in() == 2 else [X0[:2]]))
    later = compile_functions(functions, wait=False, cache_dir=tmp_path / "b")
    assert all(isinstance(f, BackgroundCompile) for f in later)
    for f in later:
        f.wait()
    assert [f.class_name() for f in compile_functions(functions, wait=False, cache_dir=tmp_path / "b")] == [
        "External",
        "External",
    ]


def test_numpy_call_gives_the_functions_outputs(tmp_path: Path) -> None:
    """Through the buffers: vectors flat, matrices dense (structural zeros as zeros), new arrays
    at every call, in the VM and compiled alike; a matrix input is read as the matrix it is
    (CasADi stores it column by column)."""
    x, y, W = ca.SX.sym("x", 3), ca.SX.sym("y", 2), ca.SX.sym("W", 2, 3)
    out = ca.vertcat(ca.sin(x) * y[0], y[1])
    fn = ca.Function("np_call", [x, y, W], [out, ca.jacobian(out, x), ca.sumsqr(x), W @ x])
    rng = np.random.default_rng(1)
    for f in (fn, codegen.compile_function(fn, cache_dir=tmp_path)):
        call = codegen.NumpyCall(f)
        for _ in range(2):
            a, b, c = rng.standard_normal(3), rng.standard_normal(2), rng.standard_normal((2, 3))
            got = call(a, b, c)
            want = [np.array(v) for v in f(a, b, c)]
            np.testing.assert_allclose(got[3], c @ a, rtol=1e-14)
            np.testing.assert_allclose(got[0], want[0].ravel(), rtol=1e-14)
            np.testing.assert_allclose(got[1], want[1], rtol=1e-14)
            assert got[1].shape == (4, 3) and got[1][3].tolist() == [0.0, 0.0, 0.0]
            np.testing.assert_allclose(got[2], want[2].ravel(), rtol=1e-14)
            again = call(a, b, c)
            assert again[0] is not got[0]
