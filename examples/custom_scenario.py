"""A scenario of your own: paper-1's team with another goal and obstacle.

Run with ``python examples/custom_scenario.py [--duration S]``. It starts from the
built-in YAML (the same schema as any scenario file), changes the goal and the
obstacle, validates the result and runs the closed loop.
"""

import argparse
from importlib import resources

import numpy as np
import yaml

from coopmpc.analysis import compute_metrics, format_metrics
from coopmpc.analysis.plots import plot_result
from coopmpc.scenario import parse_scenario
from coopmpc.simulate import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--out", default="runs/custom")
    args = parser.parse_args()

    data = yaml.safe_load((resources.files("coopmpc") / "scenarios" / "paper-1.yaml").read_text())
    data["name"] = "custom"
    data["description"] = (
        "paper-1's team carries the bar to [6, 8] past an obstacle of radius 1.5 at [2, 3, 1]"
    )
    goal = np.array(data["object_pose0"]) + [6.0, 10.2071, 0.0, 0.0]  # a pure translation
    data["object_pose_des"] = goal.tolist()
    for agent in data["agents"]:
        # a translation of the object moves every base by the same amount; the arms stay as they are
        agent["q_des"] = (np.array(agent["q0"]) + [6.0, 10.2071, 0.0, 0.0]).tolist()
    data["obstacles"] = [{"name": "pillar", "center": [2.0, 3.0, 1.0], "semi_axes": [1.5, 1.5, 1.5]}]
    data["controller"]["duration"] = args.duration

    scenario = parse_scenario(data, "custom")  # validates: grasps, bodies clear of the obstacle, bounds
    result = simulate(scenario, out_dir=args.out)
    print(format_metrics(compute_metrics(result, scenario)))
    plot_result(result, args.out, scenario)
    print(f"result and plots in {args.out}/")


if __name__ == "__main__":
    main()
