"""A scenario of your own: paper-1's team with another goal and obstacle.

Run with ``python examples/custom_scenario.py [--duration S]``. It starts from the
built-in scenario (``coopmpc show paper-1`` prints its YAML, the same schema as any
scenario file), changes the goal and the obstacle with ``with_changes`` (validated
again), lets inverse kinematics find the goal's joints (``q_des: auto``), builds the
problem (which checks the grasps, bounds and clearances) and runs the closed loop.
"""

import argparse

import coopmpc
from coopmpc.analysis import compute_metrics, format_metrics
from coopmpc.analysis.plots import plot_result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--out", default="runs/custom")
    args = parser.parse_args()

    scenario = coopmpc.load_scenario("paper-1").with_changes(
        {
            "name": "custom",
            "description": "paper-1's team carries the bar to [6, 8] past a pillar (radius 1.5) at [2, 3]",
            "object_pose_des": [6.0, 8.0, 0.907106781187, 1.570796326795],
            "agents.0.q_des": "auto",  # joints that hold the object at the goal, by inverse kinematics
            "agents.1.q_des": "auto",
            "obstacles.0.name": "pillar",
            "obstacles.0.center": [2.0, 3.0, 1.0],
            "obstacles.0.semi_axes": [1.5, 1.5, 1.5],
            "controller.duration": args.duration,
        }
    )
    problem = coopmpc.build(scenario)  # checks grasps, bodies clear of the obstacle, bounds
    result = coopmpc.simulate(problem, out_dir=args.out, progress=coopmpc.progress_printer())
    print(format_metrics(compute_metrics(result)))
    plot_result(result, args.out)
    print(f"result and plots in {args.out}/")


if __name__ == "__main__":
    main()
