"""coopmpc: nonlinear model predictive control for cooperative manipulation.

Data flows one way: scenario -> build (system model, OCP structure and situation) ->
OCP -> controller -> simulator -> result -> analysis. Start with :func:`load_scenario`,
:func:`build` and :func:`simulate`.
"""

__version__ = "0.2.0"

from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from coopmpc.build import Problem, build  # noqa: E402
from coopmpc.campaign import load_campaign  # noqa: E402  (pandas is imported when it is called)
from coopmpc.progress import log_to_stderr, progress_printer  # noqa: E402
from coopmpc.result import Result, load_result  # noqa: E402
from coopmpc.scenario import Scenario, ScenarioError, builtin_scenarios, load_scenario  # noqa: E402
from coopmpc.simulation import Progress, run_closed_loop  # noqa: E402


def simulate(
    scenario: Scenario | Problem,
    solver: str | None = None,
    duration: float | None = None,
    out_dir: str | Path | None = None,
    progress: Any = None,
    solver_options: dict[str, Any] | None = None,
    checkpoint_every: int = 100,
) -> Result:
    """Run the closed loop of a scenario (built first) or of a built :class:`Problem`.

    ``solver`` and ``duration`` default to the scenario's; ``out_dir`` receives
    ``result.npz`` (checkpointed every ``checkpoint_every`` samples); ``progress`` is
    called after every sample with a :class:`~coopmpc.simulation.Progress` (for a
    printed bar, :func:`progress_printer`); ``solver_options`` go over the scenario's.
    Never raises for a failed solve or an interruption: the result is then marked
    incomplete. Call it as often as you like; build once and pass the :class:`Problem`
    to share the model (and the compiled code) between runs.
    """
    problem = scenario if isinstance(scenario, Problem) else build(scenario)
    return run_closed_loop(problem, solver, duration, out_dir, progress, solver_options, checkpoint_every)


__all__ = [
    "Problem",
    "Progress",
    "Result",
    "Scenario",
    "ScenarioError",
    "build",
    "builtin_scenarios",
    "load_campaign",
    "load_result",
    "load_scenario",
    "log_to_stderr",
    "progress_printer",
    "simulate",
]
