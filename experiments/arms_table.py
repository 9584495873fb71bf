"""Joins benchmark.py runs of several arms and seeds into one per-arm measurement file.

    python experiments/benchmark.py --robot ur5e --seed 0 --plants kinematic mjx --output results/arms/ur5e_s0
    python experiments/benchmark.py --robot ur5e --seed 9001 --plants kinematic mjx --output results/arms/ur5e_s9001
    python experiments/arms_table.py results/arms/* --output experiments/measurements/arms_cpu_DATE.json

Each row is one (robot, seed, goal set, plant) of a benchmark.py results.json: the episodes, the
held and reached rates, the median time to reach and final error, and the goals not held (their
goal configurations, to rerun them). docs/render_results.py renders the file as the per-arm
table (robots x goal sets, one column per plant and seed); a robot name met twice for one seed
gets its folder's name added. A folder without results.json (a run that did not finish) is
reported and left out. Standard library only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="benchmark.py --output folders (or results.json files)")
    parser.add_argument("--output", type=Path, required=True, help="the joined JSON file")
    parser.add_argument("--note", default="", help="a sentence on how the runs were made (kept in the file)")
    return parser.parse_args(argv)


def run_rows(results: dict, robot: str) -> list[dict]:
    """One row per run of a benchmark.py results.json, labelled `robot`."""
    rows = []
    for run in results["runs"]:
        summary = run["summary"]
        missed = [episode for episode in run.get("episodes", []) if not episode["held_to_end"]]
        rows.append({
            "robot": robot, "seed": results["args"]["seed"], "set": run["set"], "plant": run["plant"],
            "controller": run.get("controller", "mpc"), "episodes": summary.get("num_episodes"),
            "held": summary.get("success_rate"), "reached": summary.get("reach_rate"),
            "median_time_to_reach_s": summary.get("median_time_to_reach"),
            "median_final_position_error_m": summary.get("median_final_position_error"),
            "max_joint_limit_violation_rad": summary.get("max_joint_limit_violation"),
            "wall_time_s": run.get("wall_time_s"),
            "not_held": [{"goal_configuration": e["goal_configuration"], "final_position_error_m":
                          e["final_position_error_m"], "kind": e.get("kind")} for e in missed],
        })
    return rows


def main(argv=None) -> int:
    args = parse_args(argv)
    rows, metadata, settings, missing = [], None, {}, []
    for path in args.runs:
        path = path / "results.json" if path.is_dir() else path
        if not path.is_file():
            missing.append(str(path))
            print(f"no results in {path}: left out", file=sys.stderr)
            continue
        results = json.loads(path.read_text())
        metadata = metadata or results.get("metadata")
        robot = results["robot"]
        if f"{robot} seed {results['args']['seed']}" in settings:  # two robots of one name: tell them apart
            robot = f"{robot} ({path.parent.name})"
        rows += run_rows(results, robot)
        settings[f"{robot} seed {results['args']['seed']}"] = {
            key: results["args"].get(key) for key in ("episodes", "duration", "particles", "horizon", "chunk_size")}
    if not rows:
        raise SystemExit("no benchmark results found")
    document = {"metadata": metadata, "note": args.note, "settings": settings, "missing": missing, "rows": rows}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(document, indent=1) + "\n")
    for row in rows:
        print(f"{row['robot']:>14} seed {row['seed']:>5} {row['set']:>6} {row['plant']:>9}: held "
              f"{100 * row['held']:.1f} % of {row['episodes']}")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
