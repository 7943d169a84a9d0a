"""The result file: one ``result.npz`` per run, complete and auditable, loadable with NumPy alone.

Arrays (K = 1 + S * record recorded points, S samples, N agents, B collision bodies,
Z obstacles, C state constraint rows, T torque rows):
``t`` (K), ``x`` (K, nx), ``object_pose`` (K, 6), ``object_velocity`` (K, 6), ``q`` (K, n),
``ee_pose`` (K, N, 6), ``t_sample`` (S), ``u`` (S, nu), ``solve_time`` (S), ``prep_time``
and ``feedback_time`` (S: the controller's preparation before the measurement, and its time
from the measurement to the input, the latency; NaN where nothing was prepared),
``solver_status`` (S), ``fallback`` (S, the controller braked), ``softened`` (S, the plan
needed slack), ``slack`` (S, its largest slack relative to the bound), ``reference_time`` (S, the guide's
reference time tau the cost tracked from; NaN without a guide), ``estimate`` and
``estimate_std`` (S, E: the load estimator's estimates of the parameters named in
``meta['estimated_parameters']`` after each sample's measurement, and their standard
deviations; E = 0 without an estimator), ``iterations`` (S),
``x_des`` (S, nx, the goal in force), ``u_applied`` (S, nu, the input the plant got: ``u``
delayed), ``x_measured`` (S, nx, what the controller saw), ``disturbance`` (S, 6, the wrench on the object),
``u_lower``/``u_upper`` (S, nu), ``torque``/``torque_lower``/``torque_upper`` (S, T),
``body_center`` (K, B, 3), ``body_shape`` (K, B, 3, 3), ``obstacle_center`` (K, Z, 3),
``obstacle_shape`` (K, Z, 3, 3), ``constraint``/``constraint_lower``/``constraint_upper``
(K, C), ``det_JJt`` (K, N), ``qdot`` (K, n), ``grasp_residual`` (K, 7 N), and ``meta``, a
JSON string (the scenario as built, solver, version, layout, constraint and pair names,
wall time, completeness, and ``diagnosis``: for every softened or fallback sample its
time, status, slack, most relaxed rows, nearest constraints and braking action; ``guide``
with a guide: its settings, every reference taken (when, its path, its object poses,
planning and optimisation figures) and every replan asked).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coopmpc.files import atomic_write

PER_POINT = (
    "x",
    "object_pose",
    "object_velocity",
    "q",
    "ee_pose",
    "body_center",
    "body_shape",
    "obstacle_center",
    "obstacle_shape",
    "constraint",
    "constraint_lower",
    "constraint_upper",
    "det_JJt",
    "qdot",
    "grasp_residual",
    "link_points",
)
PER_SAMPLE = (
    "u",
    "u_applied",
    "x_measured",
    "disturbance",
    "solve_time",
    "solver_status",
    "fallback",
    "softened",
    "slack",
    "reference_time",
    "estimate",
    "estimate_std",
    "prep_time",
    "feedback_time",
    "iterations",
    "x_des",
    "u_lower",
    "u_upper",
    "torque",
    "torque_lower",
    "torque_upper",
)
ARRAYS = ("t", "t_sample", *PER_POINT, *PER_SAMPLE)
#: Arrays that earlier results lack, with what they mean there (of S samples, K points).
ADDED = {
    "softened": lambda S, K: np.zeros(S, bool),
    "slack": lambda S, K: np.zeros(S),
    "reference_time": lambda S, K: np.full(S, np.nan),
    "estimate": lambda S, K: np.zeros((S, 0)),
    "estimate_std": lambda S, K: np.zeros((S, 0)),
    "prep_time": lambda S, K: np.full(S, np.nan),  # not recorded before the two phases were
    "feedback_time": lambda S, K: np.full(S, np.nan),
    "link_points": lambda S, K: np.zeros((K, 0, 3)),  # no link drawn
}


@dataclass
class Result:
    """A closed-loop run. ``meta['complete']`` is False for an interrupted or failed run."""

    arrays: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    def __getattr__(self, name: str) -> np.ndarray:
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def complete(self) -> bool:
        """Whether the run reached its final time."""
        return bool(self.meta.get("complete", False))

    def save(self, path: str | Path) -> Path:
        """Write atomically (:func:`coopmpc.files.atomic_write`): a crash or a full disk
        mid-write never leaves a broken file or a stray temporary one."""
        with atomic_write(path) as fh:
            np.savez_compressed(fh, meta=np.array(json.dumps(self.meta, default=_jsonable)), **self.arrays)
        return Path(path)


class ResultError(ValueError):
    """A result file cannot be read (damaged, or not a result); the message names the file."""


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    return str(value)


def load_result(path: str | Path) -> Result:
    """Load a result file (or the ``result.npz`` inside a run folder) and check its layout."""
    path = Path(path)
    if path.is_dir():
        path = path / "result.npz"
    if not path.exists():
        raise FileNotFoundError(f"no result at {path}: give a run folder or its result.npz")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in (*ARRAYS, "meta") if k not in data and k not in ADDED]
            if missing:
                raise ResultError(f"{path} is not a coopmpc result: missing {missing}")
            S, K = len(data["t_sample"]), len(data["t"])
            arrays = {k: data[k] if k in data else ADDED[k](S, K) for k in ARRAYS}
            meta = json.loads(str(data["meta"]))
    except ResultError:
        raise
    except Exception as e:  # noqa: BLE001 - any damage (truncated, empty, corrupted) is one message
        raise ResultError(
            f"{path} is damaged or not a result file ({type(e).__name__}: {str(e)[:120]}); run again "
            "to write it anew"
        ) from None
    K, S = len(arrays["t"]), len(arrays["t_sample"])
    for k in PER_POINT:
        if len(arrays[k]) != K:
            raise ResultError(f"{path}: {k} has {len(arrays[k])} rows, t has {K}: the file is inconsistent")
    for k in PER_SAMPLE:
        if len(arrays[k]) != S:
            raise ResultError(
                f"{path}: {k} has {len(arrays[k])} rows, t_sample has {S}: the file is inconsistent"
            )
    return Result(arrays, meta)
