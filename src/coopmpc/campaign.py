"""Campaigns: many closed loops of one scenario, swept over grids or drawn at random, on Dask.

A sweep spec (YAML, :class:`SweepSpec`) names a base scenario, the fields that vary
(``axes``: a grid of ``values``, or a seeded ``uniform``, ``normal`` or ``choice``
distribution over any dotted field path, ``plant.*`` included), the number of Monte Carlo
``draws`` per grid point, the solver and its options. :func:`run_campaign` turns it into
cases (:func:`sweep_cases`; case k's random values come from the generator seeded
``[seed, k]``, so a case is the same whatever ran before it) and runs every case as a Dask
task: on a ``LocalCluster`` of one worker process per core by default, or on a running
scheduler. Each task runs its closed loop in a process of its own (:func:`execute_case`),
so a case that crashes, hangs past ``case_time_limit`` or is invalid is recorded with its
reason and the others go on; the tasks of a worker that dies are run again by Dask.

Before the cases start, the solver of every distinct team structure is built once in this process
(:func:`warm_up`), so its code is compiled once into the cache and the workers load it from there;
each row counts the compiles its case did (0 expected, but for IPOPT's exact-Hessian retry, compiled
by the first case that needs it).

The campaign folder holds ``campaign.json`` (the spec and each session), ``cases/<id>.json``
(one row per finished case, written as it arrives: a stopped campaign loses nothing and
re-running the same command runs only the cases missing), ``campaign.parquet`` (the table,
:func:`load_campaign`), ``summary.txt``/``summary.json`` (:func:`summarise`) and
``outcome.png``; with ``keep: true`` (``--keep runs``) each case's run folder in ``runs/``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import itertools
import json
import logging
import math
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from coopmpc import __version__
from coopmpc.files import write_text_atomic
from coopmpc.scenario import ScenarioError, load_scenario, parse_scenario, set_field

log = logging.getLogger(__name__)

#: Verdicts of a case: reached the goal (1 cm, 0.01 rad) with nothing violated; ran and did
#: not; refused before running; its process died; it passed its time limit; its workers kept dying.
VERDICTS = ("reached", "not reached", "invalid", "crashed", "timeout", "lost")
RAN = VERDICTS[:2]  # the verdicts of a closed loop that ran to its end

#: Fields of a scenario that are numbers of the situation or of the plant only: cases
#: differing only in these share the compiled code (:func:`structure_key`).
RUNTIME_FIELDS = (
    "name",
    "description",
    "notes",
    "plant",
    "object_pose0",
    "object_velocity0",
    "object_pose_des",
    "obstacles.*.center",
    "obstacles.*.semi_axes",
    "obstacles.*.euler",
    "obstacles.*.velocity",
    "agents.*.q0",
    "agents.*.q_des",
    "controller.duration",
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Axis(_Strict):
    """One varying field: a grid (``values``) or a distribution (exactly one of the others).

    ``uniform: [low, high]`` and ``normal: [mean, std]`` take numbers or lists of numbers
    (drawn entry by entry, e.g. an obstacle's centre); ``choice`` draws one of its entries.
    """

    field: str = Field(description="dotted field path, e.g. obstacles.0.center or plant.object.mass")
    values: list[Any] | None = Field(None, min_length=1, description="a grid: every value in turn")
    uniform: tuple[Any, Any] | None = None
    normal: tuple[Any, Any] | None = None
    choice: list[Any] | None = Field(None, min_length=1)

    @model_validator(mode="after")
    def _one_kind(self) -> Axis:
        given = [k for k in ("values", "uniform", "normal", "choice") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"axis {self.field}: give exactly one of values (a grid), uniform, normal or choice"
                + (f", not {' and '.join(given)}" if given else "")
            )
        for kind in ("uniform", "normal"):
            pair = getattr(self, kind)
            if pair is not None:
                try:
                    a, b = np.broadcast_arrays(np.asarray(pair[0], float), np.asarray(pair[1], float))
                except (TypeError, ValueError):
                    raise ValueError(
                        f"axis {self.field}: {kind} takes two numbers or two lists of the same length"
                    ) from None
                if kind == "uniform" and np.any(b < a):
                    raise ValueError(f"axis {self.field}: uniform [low, high] needs low <= high")
                if kind == "normal" and np.any(b < 0):
                    raise ValueError(f"axis {self.field}: normal [mean, std] needs std >= 0")
        return self

    @property
    def random(self) -> bool:
        """Drawn per case (not a grid)."""
        return self.values is None

    def draw(self, rng: np.random.Generator) -> Any:
        """One value of this distribution (plain Python numbers or lists)."""
        if self.choice is not None:
            return self.choice[int(rng.integers(len(self.choice)))]
        kind = self.uniform if self.uniform is not None else self.normal
        a, b = np.broadcast_arrays(np.asarray(kind[0], float), np.asarray(kind[1], float))
        value = rng.uniform(a, b) if self.uniform is not None else rng.normal(a, b)
        return np.asarray(value).tolist()


class SweepSpec(_Strict):
    """A campaign: the base scenario, what varies, and how each case runs."""

    scenario: str = Field(description="a built-in scenario's name or a YAML file (relative to the spec)")
    changes: dict[str, Any] = Field({}, description="fixed changes of the base, by dotted field path")
    axes: list[Axis] = Field([], max_length=50)
    draws: int = Field(1, ge=1, le=1_000_000, description="Monte Carlo draws per grid point")
    seed: int = Field(0, ge=0)
    solver: str | None = Field(None, description="solver back-end (default: the scenario's)")
    solver_options: dict[str, Any] = {}
    duration: float | None = Field(None, gt=0, description="simulated time per case [s]")
    case_time_limit: float = Field(1800.0, gt=0, description="wall time after which a case is stopped [s]")
    keep: bool = Field(False, description="keep each case's run folder (result, metrics) in runs/")

    @model_validator(mode="after")
    def _draws_need_random_axes(self) -> SweepSpec:
        if self.draws > 1 and not any(a.random for a in self.axes):
            raise ValueError(
                f"draws: {self.draws} repeats identical cases; add an axis with uniform, normal or "
                "choice, or set draws: 1"
            )
        fields = [a.field for a in self.axes]
        twice = sorted({f for f in fields if fields.count(f) > 1})
        if twice:
            raise ValueError(f"axes: {', '.join(twice)} given twice; one axis per field")
        return self

    @property
    def size(self) -> int:
        """The number of cases."""
        return math.prod(len(a.values) for a in self.axes if not a.random) * self.draws


def load_sweep(path: str | Path) -> tuple[SweepSpec, Path]:
    """The spec of a sweep file and the folder its relative paths start from."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ScenarioError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: a sweep spec is a mapping (scenario:, axes:, ...)")
    try:
        return SweepSpec.model_validate(data), path.parent.resolve()
    except ValidationError as e:
        lines = [f"  {'.'.join(str(p) for p in err['loc']) or '(spec)'}: {err['msg']}" for err in e.errors()]
        raise ScenarioError(f"{path} is not a valid sweep spec:\n" + "\n".join(lines)) from None


@dataclass(frozen=True)
class Case:
    """One closed loop of a campaign: its id and its changes of the base scenario."""

    id: str
    changes: dict[str, Any]


def sweep_cases(spec: SweepSpec) -> Iterator[Case]:
    """Every case of a spec, in order: the grid points (the first axis slowest), ``draws``
    times each; case k's random values from ``numpy.random.default_rng([seed, k])``."""
    grid = [a for a in spec.axes if not a.random]
    drawn = [a for a in spec.axes if a.random]
    width = max(5, len(str(spec.size - 1)))
    for k, (point, _) in enumerate(
        itertools.product(itertools.product(*(a.values for a in grid)), range(spec.draws))
    ):
        rng = np.random.default_rng([spec.seed, k])
        changes = {a.field: v for a, v in zip(grid, point, strict=True)}
        changes.update({a.field: a.draw(rng) for a in drawn})
        yield Case(f"{k:0{width}d}", changes)


def base_data(spec: SweepSpec, spec_dir: Path) -> dict[str, Any]:
    """The base scenario as plain data, with the spec's fixed changes (sent to every case)."""
    ref = Path(spec.scenario)
    if ref.suffix in (".yaml", ".yml") and not ref.is_absolute():
        ref = spec_dir / ref
    scenario = load_scenario(ref)
    if spec.changes:
        scenario = scenario.with_changes(spec.changes)
    return scenario.model_dump(mode="json")


def case_data(base: dict[str, Any], case: Case) -> dict[str, Any]:
    """The scenario data of a case; :class:`ScenarioError` if a field path does not exist."""
    data = json.loads(json.dumps(base))
    for path, value in case.changes.items():
        set_field(data, path, value)
    return data


def _blank(node: Any, keys: list[str]) -> None:
    if not keys:
        return
    head, rest = keys[0], keys[1:]
    items = (
        range(len(node))
        if head == "*" and isinstance(node, list)
        else [head]
        if isinstance(node, dict)
        else []
    )
    for key in items:
        if isinstance(node, dict) and key not in node:
            continue
        if rest:
            _blank(node[key], rest)
        else:
            node[key] = None


def structure_key(data: dict[str, Any]) -> str:
    """What of a scenario is compiled: its data without :data:`RUNTIME_FIELDS` (as JSON)."""
    data = json.loads(json.dumps(data))
    for path in RUNTIME_FIELDS:
        _blank(data, path.split("."))
    return json.dumps(data, sort_keys=True)


def flat_values(changes: dict[str, Any]) -> dict[str, Any]:
    """Drawn values as table columns: a list field ``f`` becomes ``f[0]``, ``f[1]``, ..."""
    out: dict[str, Any] = {}

    def put(name: str, value: Any) -> None:
        if isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                put(f"{name}[{i}]", v)
        else:
            out[name] = value

    for field, value in changes.items():
        put(field, value)
    return out


class _CompileCounter(logging.Handler):
    """Counts the compiles and cache hits that :mod:`coopmpc.codegen` reports."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.compiled: list[str] = []
        self.hits = 0

    def emit(self, record: logging.LogRecord) -> None:
        status = getattr(record, "coopmpc_compile", None)
        if status == "compiled":
            self.compiled.append(record.coopmpc_function)  # type: ignore[attr-defined]
        elif status == "hit":
            self.hits += 1


@contextmanager
def _counting() -> Iterator[_CompileCounter]:
    """Count the compiles and cache hits inside the block (the codegen logger as it was after)."""
    counter = _CompileCounter()
    logger = logging.getLogger("coopmpc.codegen")
    level = logger.level
    logger.addHandler(counter)
    logger.setLevel(logging.DEBUG)
    try:
        yield counter
    finally:
        logger.removeHandler(counter)
        logger.setLevel(level)


def _first_line(error: BaseException) -> str:
    """An error's message on one line (its lines joined by '; '), at most 400 characters."""
    lines = [" ".join(line.split()) for line in str(error).splitlines() if line.strip()]
    text = "; ".join(lines).replace(":; ", ": ")
    return text[:400] + ("..." if len(text) > 400 else "")


def run_case(case: dict[str, Any], watch: Callable[[], None] | None = None) -> dict[str, Any]:
    """Run one case (``case``: its id, scenario data, changes, solver, options, duration,
    run folder) in this process and return its row (without wall time and worker)."""
    from coopmpc import build, simulate
    from coopmpc.analysis.metrics import compute_metrics

    row: dict[str, Any] = {"case": case["id"], "verdict": "invalid", "reached": False, "reason": ""}
    out = case.get("out")
    with _counting() as counter:
        try:
            problem = build(parse_scenario(case["scenario"], f"case {case['id']}"))
        except (ScenarioError, ValueError) as e:  # a drawn obstacle on the start, a goal with no way
            row["reason"] = _first_line(e)
            return row
        result = simulate(
            problem,
            solver=case.get("solver"),
            duration=case.get("duration"),
            out_dir=out,
            progress=None if watch is None else (lambda _p: watch()),
            # a case never runs on CasADi's VM while compiling (its results would depend on timing)
            solver_options={"wait_for_compiler": True, **(case.get("solver_options") or {})},
        )
    m = compute_metrics(result)
    if out:
        write_text_atomic(Path(out) / "metrics.json", json.dumps(m.as_dict(), indent=2))
    # why it is not OK: the notes first (not there, incomplete), then the first failure
    reason = "; ".join([*m.notes, *([m.first_failure] if m.first_failure else [])])
    if not m.ok and not reason:
        reason = f"not OK: {m.violation_points} violated points, {m.u_bound_violations} inputs beyond a bound"
    row.update(
        verdict="reached" if m.ok else "not reached",
        reached=m.ok,
        reason="" if m.ok else reason,
        final_position_error=m.final_position_error,
        final_angle_error=m.final_angle_error,
        time_to_converge=m.time_to_converge,
        min_clearance=min(m.min_clearance.values(), default=math.inf),
        violations=m.violation_points,
        u_bound_violations=m.u_bound_violations,
        fallbacks=m.fallbacks,
        softened=m.softened,
        solve_time_median=m.solve_time_median,
        solve_time_p95=m.solve_time_p95,
        mass_estimate_error_half_way=m.mass_estimate_error_half_way,
        mass_estimate_error_final=m.mass_estimate_error_final,
        samples=m.samples,
        compiles=len(counter.compiled),
        cache_hits=counter.hits,
    )
    return row


def _case_main(argv: list[str]) -> int:
    """``python -m coopmpc.campaign CASE.json ROW.json``: one case in a process of its own,
    which ends when the worker that started it is gone."""
    case = json.loads(Path(argv[0]).read_text())
    parent = os.getppid()

    def watch() -> None:
        if os.getppid() != parent:  # the worker died: nobody waits for this case
            os._exit(3)

    try:
        row = run_case(case, watch)
    except Exception as e:  # noqa: BLE001 - reported as the case's crash, with its cause
        row = {"case": case["id"], "verdict": "crashed", "reached": False}
        row["reason"] = f"{type(e).__name__}: {_first_line(e)}"
    write_text_atomic(Path(argv[1]), json.dumps(row))
    return 0


def execute_case(case: dict[str, Any], time_limit: float) -> dict[str, Any]:
    """A campaign's task: run ``case`` in a new Python process, stopped after ``time_limit``
    seconds, and return its row, with its wall time and the worker it ran on. Never raises
    for the case: a crash or a timeout is the row's verdict and reason."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="coopmpc-case-") as tmp:
        case_file, row_file, err_file = (Path(tmp) / n for n in ("case.json", "row.json", "stderr.txt"))
        case_file.write_text(json.dumps(case))
        timed_out = False
        with err_file.open("w") as err:
            env = {**os.environ, "PYTHONUNBUFFERED": "1"}
            proc = subprocess.Popen(
                [sys.executable, "-m", "coopmpc.campaign", str(case_file), str(row_file)],
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=env,
            )
            try:
                proc.wait(timeout=time_limit)
            except subprocess.TimeoutExpired:
                timed_out = True
                proc.kill()
                proc.wait()
        if row_file.exists():
            row = json.loads(row_file.read_text())
        elif timed_out:
            row = {"verdict": "timeout", "reason": f"not finished within case_time_limit = {time_limit:g} s"}
        else:
            tail = err_file.read_text().strip().splitlines()[-1:] or [""]
            code = proc.returncode
            how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
            row = {"verdict": "crashed", "reason": f"its process ended ({how}) {tail[0][:300]}".strip()}
    row.setdefault("case", case["id"])
    row.setdefault("reached", False)
    row["wall_time"] = time.perf_counter() - start
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def warm_up(items: list[tuple[Case, dict[str, Any]]], spec: SweepSpec) -> list[dict[str, Any]]:
    """Build the solver of each distinct team structure among the cases once, here, so that
    its code is compiled into the cache before any worker needs it; what each compiled."""
    from coopmpc import build
    from coopmpc.simulation import make_controller
    from coopmpc.solvers import prebuild

    groups: dict[str, list[tuple[Case, dict]]] = {}
    for case, data in items:
        groups.setdefault(structure_key(data), []).append((case, data))
    done = []
    for n, group in enumerate(groups.values(), 1):
        for case, data in group:  # the first case that builds; invalid ones are the cases' concern
            try:
                problem = build(parse_scenario(data, f"case {case.id}"))
            except (ScenarioError, ValueError):
                continue
            log.info(
                "compiling for team structure %d of %d (case %s, %d cases)",
                n,
                len(groups),
                case.id,
                len(group),
            )
            solver = spec.solver or problem.solver
            with _counting() as counter:  # what a case builds: the back-end and the controller's own
                controller = make_controller(problem, solver, spec.solver_options)
                prebuild(controller.backend)
                controller.wait_for_compiler()
            done.append(
                {"case": case.id, "cases": len(group), "compiled": counter.compiled, "hits": counter.hits}
            )
            break
    return done


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % for z = 1.96); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def failure_kind(verdict: str, reason: str) -> str:
    """A reason with its numbers as ``#`` (up to its first ';'), to count failures of a kind."""
    if verdict == "reached":
        return "reached"
    head = re.sub(r"[-+]?\d[\d.]*(?:e[-+]?\d+)?", "#", reason.split(";")[0])
    return f"{verdict}: {head}".strip().rstrip(":")


class Campaign:
    """A campaign folder: its spec, its finished rows, its table and summary."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.rows_dir = self.folder / "cases"

    def open(self, spec: SweepSpec, base: dict[str, Any]) -> None:
        """Start or resume: a folder holding another campaign is refused, naming what differs."""
        record = self.folder / "campaign.json"
        mine = {"spec": spec.model_dump(mode="json"), "base": base}
        if record.exists():
            try:
                theirs = json.loads(record.read_text())
                if not isinstance(theirs, dict):
                    raise ValueError("not a campaign record")
            except (OSError, ValueError) as e:
                raise ScenarioError(
                    f"{record} is damaged ({e}); delete it to go on: the finished cases in "
                    f"{self.rows_dir} are kept, and those of the same spec are not run again"
                ) from None
            for key in ("spec", "base"):
                if theirs.get(key) != mine[key]:
                    what = "sweep spec" if key == "spec" else "base scenario"
                    raise ScenarioError(
                        f"{self.folder} holds a campaign of another {what}; re-run with the same spec "
                        "to resume it, or choose another --out"
                    )
            mine["sessions"] = theirs.get("sessions", [])
        else:
            mine["sessions"] = []
        self.record = mine
        self.rows_dir.mkdir(parents=True, exist_ok=True)
        self._save_record()

    def _save_record(self) -> None:
        write_text_atomic(self.folder / "campaign.json", json.dumps(self.record, indent=1))

    def add_session(self, session: dict[str, Any]) -> None:
        """Record one run of the command (workers, cases run, cases per minute)."""
        self.record["sessions"].append(session)
        self._save_record()

    def save_row(self, row: dict[str, Any]) -> None:
        """Write one case's row (atomically: a stopped campaign keeps every finished case)."""
        write_text_atomic(self.rows_dir / f"{row['case']}.json", json.dumps(row))

    def rows(self) -> list[dict[str, Any]]:
        """Every finished case's row, in case order. A row file that cannot be read (a
        damaged disk, an edit) is moved aside to ``<id>.json.damaged``, with a warning: its
        case is not finished and runs again."""
        rows = []
        for path in sorted(self.rows_dir.glob("*.json")):
            try:
                row = json.loads(path.read_text())
                if not isinstance(row, dict) or not {"case", "verdict"} <= set(row):
                    raise ValueError("not a case's row")
            except (OSError, ValueError) as e:
                aside = path.with_name(path.name + ".damaged")
                os.replace(path, aside)
                log.warning("%s is damaged (%s): moved to %s; its case runs again", path, e, aside.name)
                continue
            rows.append(row)
        return rows

    def write_table(self) -> Path:
        """``campaign.parquet``: one row per finished case."""
        _require("pyarrow", "writing a campaign table")
        import pandas as pd

        table = pd.DataFrame(self.rows())
        path = self.folder / "campaign.parquet"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        table.to_parquet(tmp, index=False)
        os.replace(tmp, path)
        return path


def _require(module: str, what: str) -> None:
    """The campaign extra's ``module`` is importable, else a ValueError saying how to get it."""
    try:
        importlib.import_module(module)
    except ImportError:
        raise ValueError(
            f"{what} needs {module.split('.')[0]}, of the campaign extra: pip install 'coopmpc[campaign]'"
        ) from None


def load_campaign(folder: str | Path):
    """The table of a campaign folder (a pandas DataFrame, one row per finished case)."""
    _require("pandas", "reading a campaign table")
    _require("pyarrow", "reading a campaign table")
    import pandas as pd

    path = Path(folder) / "campaign.parquet"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no campaign table here (written by 'coopmpc sweep')")
    return pd.read_parquet(path)


def worst_first(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows in the order a reader wants them: the failed before the reached; of the failed,
    those that did not run (invalid, crashed, timeout, lost) first, then by final error."""
    return sorted(
        rows,
        key=lambda r: (
            bool(r.get("reached")),
            r["verdict"] in RAN,
            -float(r.get("final_position_error") or 0),
        ),
    )


def summarise(rows: list[dict[str, Any]], total: int, axes: list[str]) -> dict[str, Any]:
    """The campaign's outcome: success rate with its 95 % interval, verdicts and failure
    kinds counted, compiles during cases, and the worst cases by final error."""
    n = len(rows)
    reached = sum(bool(r.get("reached")) for r in rows)
    low, high = wilson_interval(reached, n)
    kinds = Counter(failure_kind(r["verdict"], r.get("reason", "")) for r in rows if not r.get("reached"))
    ran = [r for r in rows if r["verdict"] in RAN]
    worst = [r for r in worst_first(rows) if not r.get("reached")]
    return {
        "cases": total,
        "finished": n,
        "reached": reached,
        "success_rate": reached / n if n else float("nan"),
        "success_interval_95": [low, high],
        "verdicts": dict(Counter(r["verdict"] for r in rows)),
        "failure_kinds": dict(kinds.most_common()),
        "compiles_during_cases": sum(int(r.get("compiles") or 0) for r in ran),
        "violations_in_cases": sum(1 for r in ran if r.get("violations")),
        "wall_time_median": float(np.nanmedian([r["wall_time"] for r in rows])) if rows else float("nan"),
        "axes": axes,
        "worst": [
            {k: r.get(k) for k in ("case", "verdict", "reason", "final_position_error")} for r in worst[:10]
        ],
    }


def format_summary(s: dict[str, Any]) -> str:
    """The summary as text (what ``coopmpc sweep`` prints at the end)."""
    low, high = s["success_interval_95"]
    lines = [
        f"cases finished        {s['finished']} of {s['cases']}",
        f"reached the goal      {s['reached']} ({100 * s['success_rate']:.1f} %; 95 % interval "
        f"{100 * low:.1f}-{100 * high:.1f} %)"
        if s["finished"]
        else "reached the goal      -",
        "verdicts              " + ", ".join(f"{k} {v}" for k, v in s["verdicts"].items()),
        f"compiles during cases {s['compiles_during_cases']}",
        f"runs with violations  {s['violations_in_cases']}",
    ]
    if s["failure_kinds"]:
        lines.append("failures by kind:")
        lines += [f"  {v:4d}  {k}" for k, v in s["failure_kinds"].items()]
    return "\n".join(lines)


class _ProgressLine:
    """``[#####-----] 57/200 done  running 2  failed 3  reached 52/57 (91 %)  2.1 cases/min``."""

    def __init__(self, total: int, before: list[str], stream=None) -> None:
        self.total = total
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.counts: Counter = Counter(before)  # the verdicts of the cases finished before
        self.ran = 0

    def update(self, row: dict[str, Any] | None, running: int) -> None:
        if row is not None:
            self.counts[row["verdict"]] += 1
            self.ran += 1
        done = sum(self.counts.values())
        reached = self.counts["reached"]
        minutes = (time.perf_counter() - self.start) / 60
        rate = self.ran / minutes if minutes > 0 else 0.0  # of this session
        left = (self.total - done) / rate if rate > 0 else float("nan")
        eta = "" if left != left else f"  ~{left:.0f} min left" if left >= 1 else f"  ~{60 * left:.0f} s left"
        bar = "#" * int(30 * done / max(self.total, 1))
        line = (
            f"[{bar:-<30}] {done}/{self.total} done  running {running}  failed {done - reached}  "
            f"reached {reached}/{done}"
            + (f" ({100 * reached / done:.0f} %)" if done else "")
            + f"  {rate:.1f} cases/min{eta}"
        )
        if self.stream.isatty():
            self.stream.write("\r" + line + ("\n" if done == self.total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def dask_client(scheduler: str | None, workers: int | None):
    """A Dask client: of the scheduler at ``scheduler`` (its workers checked to import
    coopmpc), else of a new local cluster (one single-threaded worker process per core, or
    ``workers``). Returns ``(client, cluster)``, the cluster None for a scheduler's; close both."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler, timeout="30s")
        if not client.scheduler_info()["workers"]:
            log.info("waiting for a worker to join the scheduler at %s", scheduler)
            client.wait_for_workers(1)
        try:  # by a stdlib function: pickled by name, it runs on a worker without coopmpc too
            versions = client.run(importlib.metadata.version, "coopmpc")
        except importlib.metadata.PackageNotFoundError:
            client.close()
            raise ValueError(
                f"the workers of the scheduler at {scheduler} cannot import coopmpc: install it "
                "(the same version, with the campaign extra) in every worker's environment"
            ) from None
        other = {w: v for w, v in versions.items() if v != __version__}
        if other:
            log.warning("workers with another coopmpc than %s: %s", __version__, other)
        return client, None
    cluster = LocalCluster(
        n_workers=workers or os.cpu_count() or 1,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    return Client(cluster), cluster


def run_campaign(
    spec: SweepSpec,
    spec_dir: Path,
    out: str | Path,
    scheduler: str | None = None,
    workers: int | None = None,
    keep: bool | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or resume) a campaign into ``out``; returns its summary (:func:`summarise`).

    Writes the table and the summary even when stopped (Ctrl-C): re-running the same
    call runs only the cases not finished.
    """
    _require("dask.distributed", "running a campaign")
    from dask.distributed import as_completed

    out = Path(out)
    base = base_data(spec, spec_dir)
    campaign = Campaign(out)
    items = []
    for case in sweep_cases(spec):  # every field path checked before anything runs
        items.append((case, case_data(base, case)))
    campaign.open(spec, base)
    changes = {c.id: json.dumps(c.changes) for c, _ in items}
    # a case is finished when its row holds its changes (a folder's rows of other cases run again)
    done = [r for r in campaign.rows() if changes.get(r["case"]) == r.get("changes")]
    finished = {r["case"] for r in done}
    pending = [(c, d) for c, d in items if c.id not in finished]
    keep = spec.keep if keep is None else keep
    log.info(
        "campaign %s: %d cases, %d finished before, %d to run", out, len(items), len(finished), len(pending)
    )
    session: dict[str, Any] = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "coopmpc_version": __version__}
    if pending:
        session["warm_up"] = warm_up(pending, spec)
    start = time.perf_counter()
    ran = 0
    client = cluster = None
    try:
        if pending:
            client, cluster = dask_client(scheduler, workers)
            session["workers"] = len(client.scheduler_info()["workers"])
            session["scheduler"] = scheduler or "local"
            n = session["workers"]
            log.info("running on %d Dask worker%s (%s)", n, "" if n == 1 else "s", session["scheduler"])
            futures = []
            session_key = uuid.uuid4().hex[:8]  # two campaigns on one scheduler never share a task
            for case, data in pending:
                task = {
                    "id": case.id,
                    "scenario": data,
                    "solver": spec.solver,
                    "solver_options": spec.solver_options,
                    "duration": spec.duration,
                    "out": str((out / "runs" / case.id).resolve()) if keep else None,
                }
                futures.append(
                    client.submit(
                        execute_case,
                        task,
                        spec.case_time_limit,
                        key=f"case-{case.id}-{session_key}",
                        pure=False,
                    )
                )
            case_of = {f.key: c for f, (c, _) in zip(futures, pending, strict=True)}
            bar = _ProgressLine(len(items), [r["verdict"] for r in done]) if progress else None
            for future in as_completed(futures):
                case = case_of[future.key]
                try:
                    row = future.result()
                except Exception as e:  # noqa: BLE001 - Dask gave up on it (its workers kept dying)
                    row = {"case": case.id, "verdict": "lost", "reached": False}
                    row.update(reason=f"{type(e).__name__}: {_first_line(e)}", wall_time=float("nan"))
                row["changes"] = json.dumps(case.changes)
                row.update(flat_values(case.changes))
                campaign.save_row(row)
                ran += 1
                if bar is not None:
                    busy = sum(len(v) for v in client.processing().values())  # assigned, some queued
                    bar.update(row, min(busy, sum(client.nthreads().values())))
    finally:
        minutes = (time.perf_counter() - start) / 60
        session.update(
            cases_run=ran, minutes=minutes, cases_per_minute=ran / minutes if minutes > 0 else None
        )
        campaign.add_session(session)
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        summary = finish(campaign, len(items), list(flat_values(items[0][0].changes)) if items else [])
    return summary


def finish(campaign: Campaign, total: int, axes: list[str]) -> dict[str, Any]:
    """Write the table, the summary and the outcome plot of the rows finished so far."""
    from coopmpc.analysis.plots import plot_campaign

    rows = campaign.rows()
    summary = summarise(rows, total, axes)
    if rows:
        campaign.write_table()
        plot_campaign(rows, axes, campaign.folder / "outcome.png")
    write_text_atomic(campaign.folder / "summary.json", json.dumps(summary, indent=2))
    write_text_atomic(campaign.folder / "summary.txt", format_summary(summary) + "\n")
    return summary


if __name__ == "__main__":
    sys.exit(_case_main(sys.argv[1:]))
