"""Closed-loop simulation: the NMPC controller against an independent plant integration.

The plant integrates the true coupled dynamics f(x, u) with SciPy's adaptive
DOP853 at tight tolerances (independent of the controller's fixed-step RK4) and
records ``record_per_sample`` points per sampling period, so that constraints are
audited between samples too. An interrupted (Ctrl-C) or failing run still writes a
valid result of the steps done, marked incomplete.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from coopmpc import __version__
from coopmpc.controller import Controller, StepInfo
from coopmpc.ocp import OptimalControlProblem
from coopmpc.result import Result
from coopmpc.scenario import Scenario
from coopmpc.solvers import make_backend
from coopmpc.system import System


class Plant:
    """The true system: ``step(x, u, t0, h)`` integrates over one sampling period."""

    def __init__(
        self,
        system: System,
        rtol: float = 1e-10,
        atol: float = 1e-10,
        record: int = 10,
        max_evaluations: int = 200_000,
    ) -> None:
        self.f = system.f
        self.rtol, self.atol, self.record = rtol, atol, record
        self.max_evaluations = max_evaluations

    def step(self, x: np.ndarray, u: np.ndarray, t0: float, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(t, x) at ``record`` points in (t0, t0 + h], the last at t0 + h."""
        f = self.f
        calls = [0]

        def rhs(_t: float, y: np.ndarray) -> np.ndarray:
            calls[0] += 1
            if calls[0] > self.max_evaluations:
                raise RuntimeError(
                    f"plant integration from t = {t0:.3f} s needed more than {self.max_evaluations} steps "
                    "(is the system at a singular configuration?)"
                )
            return np.asarray(f(y, u)).ravel()

        sol = solve_ivp(
            rhs,
            (t0, t0 + h),
            x,
            method="DOP853",
            rtol=self.rtol,
            atol=self.atol,
            t_eval=t0 + h * np.arange(1, self.record + 1) / self.record,
        )
        if not sol.success or not np.all(np.isfinite(sol.y)):
            raise RuntimeError(f"plant integration failed at t = {t0:.3f} s: {sol.message}")
        return sol.t, sol.y.T


@dataclass
class Progress:
    """What a progress callback receives after every sample."""

    step: int
    steps: int
    t: float
    info: StepInfo
    error_norm: float


class _Recorder:
    """Collects the run; turns it into a :class:`Result` at any moment."""

    def __init__(self, scenario: Scenario, system: System, meta: dict[str, Any]) -> None:
        self.scenario, self.system, self.meta = scenario, system, meta
        self.t: list[float] = []
        self.x: list[np.ndarray] = []
        self.samples: list[tuple[float, StepInfo]] = []

    def result(self, complete: bool, status: str, wall: float) -> Result:
        sys_ = self.system
        X = np.array(self.x).reshape(-1, sys_.nx)
        K = len(X)
        m, n_b = sys_.m, sys_.n_bodies
        x_O, v_O, q = X[:, :m], X[:, m : 2 * m], X[:, 2 * m :]
        if K:  # mapped outputs are concatenated horizontally, one block per point
            ee = np.array(sys_.ee_pose.map(K)(q.T)).reshape(sys_.n_agents, K, 6).transpose(1, 0, 2)
            centers, shapes, _ = sys_.bodies.map(K)(X.T)
            centers = np.array(centers).reshape(n_b, K, 3).transpose(1, 0, 2)
            shapes = np.array(shapes).reshape(n_b, 3, K, 3).transpose(2, 0, 1, 3)
        else:
            ee, centers, shapes = (
                np.zeros((0, sys_.n_agents, 6)),
                np.zeros((0, n_b, 3)),
                np.zeros((0, n_b, 3, 3)),
            )
        obs = self.scenario.obstacles
        infos = [s[1] for s in self.samples]
        arrays = {
            "t": np.array(self.t, float),
            "x": X,
            "object_pose": x_O @ sys_.S,
            "object_velocity": v_O @ sys_.S,
            "q": q,
            "ee_pose": ee,
            "t_sample": np.array([s[0] for s in self.samples], float),
            "u": np.array([i.u for i in infos], float).reshape(-1, sys_.nu),
            "solve_time": np.array([i.solve_time for i in infos], float),
            "solver_status": np.array([i.status for i in infos], dtype=str),
            "fallback": np.array([i.fallback for i in infos], bool),
            "iterations": np.array([i.iterations for i in infos], int),
            "body_center": centers,
            "body_shape": shapes,
            "obstacle_center": np.array([o.center for o in obs], float).reshape(-1, 3),
            "obstacle_shape": np.array([o.shape for o in obs], float).reshape(-1, 3, 3),
        }
        meta = {
            **self.meta,
            "complete": complete,
            "status": status,
            "wall_time": wall,
            "samples_done": len(self.samples),
        }
        return Result(arrays, meta)


def _solver_options_json(options: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v)) for k, v in options.items()
    }


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def simulate(
    scenario: Scenario,
    solver: str | None = None,
    duration: float | None = None,
    out_dir: str | Path | None = None,
    progress: Callable[[Progress], None] | None = None,
    solver_options: dict[str, Any] | None = None,
    checkpoint_every: int = 100,
) -> Result:
    """Run the closed loop of a scenario; write ``out_dir/result.npz`` if out_dir is given.

    Never raises for a failed solve (the controller falls back) or an interruption
    (Ctrl-C): the result then holds the steps done and ``meta['complete']`` is False.
    """
    wall0 = time.perf_counter()
    system = scenario.system
    ctrl = scenario.controller
    solver = solver or ctrl.solver
    duration = ctrl.duration if duration is None else duration
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration}")
    ocp = OptimalControlProblem(scenario, system)
    backend = make_backend(solver, ocp, {**ctrl.solver_options, **(solver_options or {})}, ctrl.time_limit)
    controller = Controller(ocp, backend)
    plant = Plant(system)
    steps = int(round(duration / ctrl.h))
    meta = {
        "coopmpc_version": __version__,
        "scenario": scenario.model_dump(mode="json"),
        "solver": solver,
        "solver_options": _solver_options_json(backend.options),
        "h": ctrl.h,
        "horizon": ctrl.horizon,
        "duration": duration,
        "record_per_sample": plant.record,
        "state_names": system.state_names,
        "input_names": system.input_names,
        "task": list(system.task),
        "q_layout": {a.name: a.chain.joint_names for a in system.agents},
        "body_names": system.body_names(),
        "body_kinds": ["agent"] * system.n_agents + ["object"],
        "obstacle_names": [o.name for o in scenario.obstacles],
        "u_des": ocp.u_hold.tolist(),
        "x_des": ocp.x_des.tolist(),
        "P": ocp.P.tolist(),
        "build_time": time.perf_counter() - wall0,
    }
    rec = _Recorder(scenario, system, meta)
    x = scenario.x0()
    rec.t.append(0.0)
    rec.x.append(x)
    out_path = Path(out_dir) / "result.npz" if out_dir is not None else None
    status, complete = "running", False
    e_des = ocp.x_des
    previous_handler = None
    if threading.current_thread() is threading.main_thread():
        previous_handler = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        for k in range(steps):
            t = k * ctrl.h
            info = controller.step(x)
            rec.samples.append((t, info))
            ts, xs = plant.step(x, info.u, t, ctrl.h)
            rec.t.extend(ts)
            rec.x.extend(xs)
            x = xs[-1]
            if progress is not None:
                err = float(np.linalg.norm(x[: system.m] - e_des[: system.m]))
                progress(Progress(k + 1, steps, t + ctrl.h, info, err))
            if out_path is not None and checkpoint_every and (k + 1) % checkpoint_every == 0:
                rec.result(False, "running", time.perf_counter() - wall0).save(out_path)
        status, complete = "complete", True
    except KeyboardInterrupt:
        status = "interrupted"
    except Exception as e:  # noqa: BLE001 - any failure must still leave a result
        status = f"failed: {type(e).__name__}: {e}"
    finally:
        if previous_handler is not None:
            signal.signal(signal.SIGTERM, previous_handler)
    result = rec.result(complete, status, time.perf_counter() - wall0)
    if out_path is not None:
        result.save(out_path)
    return result
