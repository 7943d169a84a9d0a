"""The controller in a loop of your own, as on a robot: the real-time iteration back-end.

Run with ``python examples/realtime_loop.py [--scenario paper-1] [--duration S]
[--sensitivities frozen]`` (the last: f's Jacobian once per RK4 substep in the preparation,
docs/solvers.md).
Everything symbolic (the model, the OCP, the compiled linearisation) is built once,
before the loop; each tick measures the state, calls ``Controller.step`` (the feedback:
the QP with the measurement), applies the input, and then ``Controller.prepare`` (the
linearisation at the shifted plan, which needs no measurement) while the robot moves.
Here the plant simulation stands in for the robot and its state estimator. Half way
through, the operator sends a second goal (``set_goal``) and the obstacle is seen
somewhere else (``set_obstacles``): both are runtime parameters of the compiled code,
so nothing is rebuilt or compiled and the loop keeps its timing (the feedback after
such a change linearises anew). The loop reports the two phases (``StepInfo.prep_time``,
``StepInfo.feedback_time``: the latency from the measurement to the input) and every
tick whose computation missed the sampling period.
"""

import argparse
import time

import numpy as np

import coopmpc
from coopmpc.controller import Controller
from coopmpc.simulation import Plant
from coopmpc.solvers import make_backend


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-1")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument(
        "--second-goal",
        type=float,
        nargs="+",
        default=[8.0, 6.0],
        help="x y of the object's second goal (its other coordinates kept)",
    )
    parser.add_argument(
        "--obstacle-shift",
        type=float,
        nargs=3,
        default=[0.0, -1.0, 0.0],
        help="where the first obstacle is seen to have moved at the same time [m]",
    )
    parser.add_argument(
        "--sensitivities",
        choices=["exact", "frozen"],
        default="exact",
        help="how the preparation differentiates the RK4 step (rti's option sensitivities)",
    )
    args = parser.parse_args()

    problem = coopmpc.build(coopmpc.load_scenario(args.scenario))
    h = problem.config.h
    built = time.perf_counter()
    ocp = problem.ocp()  # once: model, transcription, constraints
    # once: generated C, compiled or loaded from the cache (waiting for the compiler: a robot
    # would not start on CasADi's virtual machine)
    backend = make_backend("rti", ocp, {"wait_for_compiler": True, "sensitivities": args.sensitivities})
    controller = Controller(ocp, backend)
    robot = Plant(problem.system)  # stands in for the robot and its state estimate
    print(f"{problem.name}: built in {time.perf_counter() - built:.1f} s, sampling period {1e3 * h:.0f} ms")

    x = problem.x0.copy()
    ticks = int(round(args.duration / h))
    prep, feedback, tick_times, missed, fallbacks = [], [], [], 0, 0
    for k in range(ticks):
        tick = time.perf_counter()
        if k == ticks // 2:  # a new goal and a moved obstacle, taking effect at this tick
            goal = ocp.x_des[: problem.system.m].copy()
            goal[: len(args.second_goal)] = args.second_goal
            controller.set_goal(goal)
            if problem.obstacle_names:
                centers = problem.situation.obstacle_center.copy()
                centers[0] += args.obstacle_shift
                controller.set_obstacles(centers=centers)
            changed = time.perf_counter() - tick
            print(f"t = {k * h:.1f} s: new goal {np.round(goal, 3).tolist()} (set in {1e3 * changed:.1f} ms)")
        info = controller.step(x)  # measurement -> feedback -> input
        _, xs = robot.step(x, info.u, k * h, h)  # the robot moves over one period, while ...
        prepared = time.perf_counter()
        controller.prepare()  # ... the controller prepares the next tick
        computing = info.feedback_time + time.perf_counter() - prepared
        tick_times.append(computing)
        missed += computing > h
        fallbacks += info.fallback
        if k > 0:  # the first call converges fully (an initialisation)
            prep.append(info.prep_time)
            feedback.append(info.feedback_time)
        x = xs[-1]

    error = np.abs(x[: problem.system.m] - ocp.x_des[: problem.system.m])
    print(f"ticks {ticks}, missed deadlines {missed}, fallbacks {fallbacks}")
    print(
        f"median preparation {1e3 * np.nanmedian(prep):.2f} ms, "
        f"feedback (measurement to input) {1e3 * np.median(feedback):.2f} ms"
    )
    print(f"longest tick (feedback + preparation) {1e3 * max(tick_times):.1f} ms (deadline {1e3 * h:.0f} ms)")
    print(f"largest pose error to the current goal after {args.duration:.0f} s: {error.max():.2e} (m or rad)")


if __name__ == "__main__":
    main()
