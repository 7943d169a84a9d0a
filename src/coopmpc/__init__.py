"""coopmpc: nonlinear model predictive control for cooperative manipulation.

Data flows one way: scenario -> system model -> OCP -> controller -> simulator ->
result -> analysis. Start with :func:`load_scenario` and :func:`simulate`.
"""

__version__ = "0.1.0"

from coopmpc.result import Result, load_result  # noqa: E402
from coopmpc.scenario import ScenarioError, builtin_scenarios, load_scenario  # noqa: E402


def simulate(*args, **kwargs):
    """Run a scenario's closed loop (see :func:`coopmpc.simulate.simulate`)."""
    from coopmpc.simulate import simulate as _simulate

    return _simulate(*args, **kwargs)


__all__ = ["Result", "ScenarioError", "builtin_scenarios", "load_result", "load_scenario", "simulate"]
