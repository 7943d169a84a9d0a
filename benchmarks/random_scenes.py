"""Random scenes nobody tuned: how often a team reaches its goal past spheres beside its path, and
whether every run, arriving or not, stays inside every constraint.

Run with ``python benchmarks/random_scenes.py [--team paper-1 paper-2] [--scenes 100]
[--solver rti] [--seed 0] [--guide] [--out DIR]``. Per team, ``--scenes`` scenes are drawn from
one seeded generator, as a user would set up a study: the goal 6-12 m from the start in
a random direction of the plane (the object's orientation kept, the joints at the goal
by inverse kinematics), and spheres whose centres lie within a band around the straight
path, anywhere along its middle (paper-1's two-agent team: 1-3 spheres of radius
0.8-2 m within 2.5 m of the path; paper-2's three-agent team: 0-2 spheres of radius
0.5-1.2 m within 3 m). A draw that puts a sphere on a body at the start or at the goal
is rejected by the build (the scenario check) and drawn again. Every scene is run
once, closed loop, on the plant, and audited at every recorded point.

Prints one row per scene and a summary per team: the share that reached the goal (1 cm,
0.01 rad), the share with no violation and no collision at any recorded point, and the
failures counted by kind (stopped short without violating anything, braked and stopped
short (fallbacks), violated, stalled plant, other), each with the metrics' own reason.

``--guide`` runs every scene with the global guide (``controller.guide`` at its defaults,
docs/guide.md): a scene where the planner finds no way is not run (outcome "no path", its
reason the planner's), and the summary adds the planner's success rate, the share of the
planned scenes that reached the goal, and the planning and optimisation times (median, p95).
The scenes are the same with and without the guide (one generator, one seed).
``--set KEY=VALUE`` (repeatable, values as YAML) changes every scene's scenario alike, for
instance ``--set controller.check_midpoints=true``; the scenes drawn are the same.
``--against ROWS.json [...]`` compares with other studies of the same scenes (rows.json
files, a later file's row of a scene replacing an earlier's, as re-runs do): only the
summary; nothing is run when the rows come from ``--rows`` too, otherwise after the run.
``--workers N`` runs the scenes as Dask tasks on a local cluster of N worker processes,
``--scheduler ADDRESS`` on the workers of a running Dask scheduler (the ``campaign``
extra; ``--out`` then names a folder the workers write the runs into, on their machines):
the scenes are drawn here, in order, and their rows printed and kept as they finish; a
scene whose task fails is a row of its own (outcome "error", not counted as run), and
Ctrl-C or SIGTERM stops the study with the rows finished so far. Without either the
scenes run one after the other in this process. Every run waits for the compiler on a
cache miss, so that no row depends on how fast the code was compiled.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import coopmpc
from coopmpc.analysis import compute_metrics
from coopmpc.cli import key_value_pairs
from coopmpc.files import write_text_atomic
from coopmpc.guide import NoPathError
from coopmpc.interrupts import interruptible
from coopmpc.scenario import ScenarioError

TEAMS = {
    # spheres (count range, radius range, band half-width around the path)
    "paper-1": ((1, 3), (0.8, 2.0), 2.5),
    "paper-2": ((0, 2), (0.5, 1.2), 3.0),
}


def draw_scene(team: str, rng: np.random.Generator, index: int) -> coopmpc.Scenario:
    """One random scene of a team (redrawn until the scenario builds: start and goal clear)."""
    base = coopmpc.load_scenario(team)
    (n_lo, n_hi), (r_lo, r_hi), band = TEAMS[team]
    start = np.asarray(base.object_pose0, float)
    for _ in range(100):
        distance, heading = rng.uniform(6.0, 12.0), rng.uniform(-np.pi, np.pi)
        direction = np.array([np.cos(heading), np.sin(heading)])
        goal = start.copy()
        goal[:2] += distance * direction
        normal = np.array([-direction[1], direction[0]])
        obstacles = []
        for z in range(rng.integers(n_lo, n_hi + 1)):
            along, across, radius = rng.uniform(0.2, 0.8), rng.uniform(-band, band), rng.uniform(r_lo, r_hi)
            c = start[:2] + along * distance * direction + across * normal
            obstacles.append(
                {
                    "name": f"sphere{z + 1}",
                    "center": [float(c[0]), float(c[1]), 1.0],
                    "semi_axes": [radius] * 3,
                }
            )
        sc = base.with_changes(
            {
                "name": f"{team}-random-{index}",
                "object_pose_des": goal.tolist(),
                "obstacles": obstacles,
                **{f"agents.{i}.q_des": "auto" for i in range(len(base.agents))},
            }
        )
        try:
            coopmpc.build(sc)
        except ScenarioError:
            continue
        return sc
    raise RuntimeError(f"no admissible scene of {team} in 100 draws")


def classify(m) -> str:
    """The kind of a run's outcome (a run that braked at some samples and still arrived,
    with nothing violated, has reached the goal; the summary counts those apart)."""
    if m.complete and m.converged and not (m.violation_points or m.u_bound_violations):
        return "reached"
    if not m.complete:
        return "stalled plant" if "stalled" in m.status else "incomplete"
    if m.violation_points or m.u_bound_violations:
        return "violated"
    if m.fallbacks:
        return "fallbacks"
    if not m.converged:
        return "stopped short"
    return "other"


def run_scene(
    sc: coopmpc.Scenario, base: dict, solver: str, duration: float | None, out: Path | None
) -> dict:
    """One scene's closed loop and its row (here or on a Dask worker); the row has ``signal``
    when a Ctrl-C or SIGTERM stopped the run (simulate kept what it did)."""
    wall = time.perf_counter()
    try:
        result = coopmpc.simulate(
            sc, solver=solver, duration=duration, out_dir=out, solver_options={"wait_for_compiler": True}
        )
    except NoPathError as e:
        return {**base, "outcome": "no path", "wall s": time.perf_counter() - wall, "why": str(e)}
    if result.meta.get("signal"):
        return {**base, "signal": result.meta["signal"]}
    m = compute_metrics(result)
    guide = result.meta.get("guide")
    row = {
        **base,
        "outcome": classify(m),
        "final err m": m.final_position_error,
        "min clear m": min(m.min_clearance.values()) if m.min_clearance else float("nan"),
        "violations": m.violation_points + m.u_bound_violations,
        "fallbacks": m.fallbacks,
        "softened": m.softened,
        "median ms": 1e3 * m.solve_time_median,
        "wall s": time.perf_counter() - wall,
        "why": m.first_failure or "; ".join(m.notes),
    }
    if guide:
        first = guide["references"][0]
        row.update(
            {
                "plan s": first["plan_time"],
                "optimise s": first["optimise_time"],
                "optimised": first["optimised"],
                "path m": first["path_length"],
                "replans": len(guide["replans"]),
                "replans taken": sum(bool(e.get("taken")) for e in guide["replans"]),
            }
        )
    return row


def print_row(row: dict) -> None:
    """A scene's line."""
    team, k = row["team"], row["scene"]
    if row["outcome"] in ("no path", "error"):
        print(f"{team} {k:3d}  spheres {row['spheres']}  {row['outcome']}: {row['why']}", flush=True)
        return
    counts = f"viol {row['violations']:3d}  fallbacks {row['fallbacks']:3d}  softened {row['softened']:3d}"
    print(
        f"{team} {k:3d}  spheres {row['spheres']}  {row['distance']:5.1f} m  {row['outcome']:<14} "
        f"err {row['final err m']:7.3f} m  clear {row['min clear m']:6.3f} m  {counts}  "
        f"{row['why'][:160]}",
        flush=True,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--team", nargs="+", default=list(TEAMS), choices=list(TEAMS))
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--solver", default="rti")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--first", type=int, default=0, help="start at this scene (the earlier ones drawn, not run)"
    )
    parser.add_argument(
        "--only", type=int, nargs="+", help="run only these scenes (the others drawn, not run): a re-run"
    )
    parser.add_argument("--duration", type=float, help="simulated time per scene (default: the team's)")
    parser.add_argument("--guide", action="store_true", help="run every scene with the global guide")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change every scene's scenario (repeatable; values as YAML), e.g. controller.rk_substeps=4",
    )
    parser.add_argument("--out", type=Path, help="keep every run's result and the rows (rows.json) here")
    parser.add_argument(
        "--rows", type=Path, nargs="+", help="summarise these rows.json files instead of running"
    )
    parser.add_argument(
        "--against", type=Path, nargs="+", help="rows.json of a study of the same scenes to compare with"
    )
    parser.add_argument(
        "--workers", type=int, help="run the scenes on a local Dask cluster of this many workers"
    )
    parser.add_argument(
        "--scheduler", metavar="ADDRESS", help="run the scenes on a running Dask scheduler's workers"
    )
    args = parser.parse_args()
    try:
        changes = key_value_pairs(args.set, "--set", "controller.check_midpoints=true")
        for team in args.team if changes else []:
            coopmpc.load_scenario(team).with_changes(changes)  # checked before any scene is run
    except (ValueError, ScenarioError) as e:
        parser.error(str(e))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = _merged(args.rows) if args.rows else []
    tasks = []  # (scenario, row base, out folder) of every scene to run, drawn in order
    for team in args.team if not args.rows else []:
        rng = np.random.default_rng([args.seed, list(TEAMS).index(team)])
        for k in range(args.scenes):
            sc = draw_scene(team, rng, k)
            if k < args.first or (args.only and k not in args.only):
                continue
            if args.guide:
                sc = sc.with_changes({"controller.guide": {}})
            if changes:
                sc = sc.with_changes(changes)
            goal = np.asarray(sc.object_pose_des[:2]) - np.asarray(sc.object_pose0[:2])
            base = {
                "team": team,
                "solver": args.solver,
                "scene": k,
                "spheres": len(sc.obstacles),
                "distance": float(np.linalg.norm(goal)),
            }
            tasks.append((sc, base, (args.out / sc.name).resolve() if args.out else None))

    def keep(row: dict) -> None:
        rows.append(row)
        print_row(row)
        if args.out:  # after every scene: a study cut short keeps its rows
            ordered = sorted(rows, key=lambda r: (r["team"], r["scene"]))
            write_text_atomic(args.out / "rows.json", json.dumps(ordered, indent=1))

    if tasks and (args.workers or args.scheduler):
        from dask.distributed import as_completed

        from coopmpc.campaign import dask_client

        client, cluster = dask_client(args.scheduler, args.workers)
        try:
            with interruptible():  # SIGTERM as Ctrl-C: the rows so far kept, the cluster closed
                futures = [
                    client.submit(run_scene, sc, base, args.solver, args.duration, out, pure=False)
                    for sc, base, out in tasks
                ]
                base_of = {f.key: base for f, (_, base, _) in zip(futures, tasks, strict=True)}
                for future in as_completed(futures):
                    try:
                        row = future.result()
                    except Exception as e:  # noqa: BLE001 - the scene's task failed: a row that says so
                        why = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                        row = {**base_of[future.key], "outcome": "error", "why": why}
                    if "signal" not in row:  # a worker's own signal: the scene did not finish
                        keep(row)
        except KeyboardInterrupt as e:
            print(
                f"stopped by {getattr(e, 'name', 'SIGINT')}: {len(rows)} of {len(tasks)} scenes kept",
                file=sys.stderr,
            )
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    else:
        for sc, base, out in tasks:
            row = run_scene(sc, base, args.solver, args.duration, out)
            if "signal" in row:  # Ctrl-C or SIGTERM: simulate kept the run; stop the study
                print(f"stopped by {row['signal']} in scene {row['scene']}", file=sys.stderr)
                break
            keep(row)
    rows.sort(key=lambda r: (r["team"], r["scene"]))
    print()
    summary(rows, args.team, args.solver, args.guide or any("plan s" in r for r in rows))
    if args.against:
        other = _merged(args.against)
        for team in args.team:
            done = {r["scene"] for r in rows if r["team"] == team}
            if not done:
                continue
            both = [r for r in other if r["team"] == team and r["scene"] in done]
            mine = [r for r in rows if r["team"] == team and r["scene"] in {o["scene"] for o in both}]
            print(f"\n{team}, the same {len(both)} scenes side by side:")
            for label, group in (("this study", mine), ("against", both)):
                ran = [r for r in group if r["outcome"] not in ("no path", "error")]
                reached = sum(r["outcome"] == "reached" for r in group)
                print(f"  {label:<11} reached {reached}/{len(group)} ({len(ran)} run)")
            planned = {r["scene"] for r in mine if r["outcome"] != "no path"}
            sub = [r for r in both if r["scene"] in planned]
            print(
                f"  on the {len(planned)} scenes the planner found a way: this study reached "
                f"{sum(r['outcome'] == 'reached' for r in mine if r['scene'] in planned)}, against "
                f"{sum(r['outcome'] == 'reached' for r in sub)}"
            )
    return 0


def _merged(files: list[Path]) -> list[dict]:
    """The rows of several rows.json files, a later file's row of a (team, scene) replacing an earlier's."""
    rows: dict[tuple[str, int], dict] = {}
    for f in files:
        for r in json.loads(f.read_text()):
            rows[(r["team"], r["scene"])] = r
    return sorted(rows.values(), key=lambda r: (r["team"], r["scene"]))


def summary(rows: list[dict], teams: list[str], solver: str, guided: bool) -> None:
    """Per team: outcomes by kind, safety, and with the guide the planner's figures."""
    for team in teams:
        mine = [r for r in rows if r["team"] == team]
        if not mine:
            continue
        n = len(mine)
        # the solver each row records (rows of studies before it was recorded: the one given)
        solver = ", ".join(sorted({r.get("solver", solver) for r in mine}))
        kinds: dict[str, int] = {}
        for r in mine:
            kinds[r["outcome"]] = kinds.get(r["outcome"], 0) + 1
        ran = [r for r in mine if r["outcome"] not in ("no path", "error")]
        safe = sum(r["violations"] == 0 and r["min clear m"] >= 0 for r in ran)
        print(
            f"{team} ({solver}{', guide' if guided else ''}): "
            f"reached {kinds.get('reached', 0)}/{n}, "
            f"no violation and no collision {safe}/{len(ran)} run; "
            + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
        )
        if guided and n:
            planned = [r for r in ran if "plan s" in r]
            reached = sum(r["outcome"] == "reached" for r in planned)
            print(
                f"  planner found a path in {len(planned)}/{n}; of those reached {reached}/{len(planned)}; "
                f"reference optimised in {sum(r['optimised'] for r in planned)}/{len(planned)}; "
                f"replans asked {sum(r['replans'] for r in planned)}, "
                f"taken {sum(r['replans taken'] for r in planned)}"
            )
            for key in ("plan s", "optimise s"):
                v = np.array([r[key] for r in planned])
                if v.size:
                    print(f"  {key[:-2]} time: median {np.median(v):.2f} s, p95 {np.percentile(v, 95):.2f} s")
        braked = sum(r["outcome"] == "reached" and r["fallbacks"] > 0 for r in mine)
        print(f"  reached after braking at some samples: {braked}")
        for spheres in sorted({r["spheres"] for r in mine}):
            sub = [r for r in mine if r["spheres"] == spheres]
            reached = sum(r["outcome"] == "reached" for r in sub)
            print(f"  {spheres} spheres: reached {reached}/{len(sub)}")


if __name__ == "__main__":
    sys.exit(main())
