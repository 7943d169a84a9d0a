"""The controller in a loop of your own, as on a robot: the real-time iteration back-end.

Run with ``python examples/realtime_loop.py [--scenario paper-1] [--duration S]``.
Everything symbolic (the model, the OCP, the compiled linearisation) is built once,
before the loop; each tick only measures the state, calls ``Controller.step`` and
applies the input. Here the plant simulation stands in for the robot and its state
estimator. The loop reports the rti back-end's two phases (preparation: the
linearisation at the shifted plan, which a robot can run before the measurement
arrives; feedback: the QP with the measurement) and every tick whose computation
missed the sampling period.
"""

import argparse
import time

import numpy as np

from coopmpc import load_scenario
from coopmpc.controller import Controller
from coopmpc.ocp import OptimalControlProblem
from coopmpc.simulate import Plant
from coopmpc.solvers import make_backend


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-1")
    parser.add_argument("--duration", type=float, default=30.0)
    args = parser.parse_args()

    scenario = load_scenario(args.scenario)
    h = scenario.controller.h
    built = time.perf_counter()
    ocp = OptimalControlProblem(scenario)  # once: model, transcription, constraints
    backend = make_backend("rti", ocp)  # once: generated C, compiled or loaded from the cache
    controller = Controller(ocp, backend)
    robot = Plant(scenario.system)  # stands in for the robot and its state estimate
    print(f"{scenario.name}: built in {time.perf_counter() - built:.1f} s, sampling period {1e3 * h:.0f} ms")

    x = scenario.x0()
    prep, feedback, missed, fallbacks = [], [], 0, 0
    for k in range(int(round(args.duration / h))):
        tick = time.perf_counter()
        info = controller.step(x)  # measure -> solve -> input
        if time.perf_counter() - tick > h:
            missed += 1
        fallbacks += info.fallback
        if k > 0:  # the first call converges fully (an initialisation)
            prep.append(backend.last_preparation_time)
            feedback.append(backend.last_feedback_time)
        _, xs = robot.step(x, info.u, k * h, h)  # apply u over one period
        x = xs[-1]

    error = np.abs(x[: scenario.system.m] - np.asarray(scenario.object_pose_des))
    print(f"ticks {k + 1}, missed deadlines {missed}, fallbacks {fallbacks}")
    print(f"median preparation {1e3 * np.median(prep):.2f} ms, feedback {1e3 * np.median(feedback):.2f} ms")
    print(f"largest object pose error after {args.duration:.0f} s: {error.max():.2e} (m or rad)")


if __name__ == "__main__":
    main()
