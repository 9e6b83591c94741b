"""Objects that leave the table during the grasp task, in finished runs' evaluation episodes (JSON).

An object pushed or flung off the table lands on the ground (``scene.ground_z_m``, 0.75 m below the table top),
so its ``grasp_lift_m`` is about -0.7 m; in runs from before the scene had a ground it fell until the grasp task
ended, tens of metres below zero. Such a grasp is a failure either way (the
success test needs the object held and higher than it started); this counts how often it happens, and
splits the falls by whether the hand had gripped the object after closing (at least ``min_fingers`` of the
run's ``evaluate.grasp``: a grasp lost while carrying, or the object squeezed out) or never had (pushed off).
It reads ``metrics/eval_episodes.csv`` and ``params.yaml`` of each run folder and simulates nothing:
    python benchmarks/grasp_falls.py results/paper-budget/runs/*/ [--drop-m M]
"""

import argparse
import collections
import json
from pathlib import Path

import yaml

from dqpipe.cli import exit_status
from dqpipe.config import GRASP_BEFORE_PARAMS
from dqpipe.tables import read_run_episodes


def min_fingers(run_dir: Path) -> int:
    """The run's ``evaluate.grasp.min_fingers`` (runs from before it was a param: the grasp they ran)."""
    params_file = run_dir / "params.yaml"
    params = yaml.safe_load(params_file.read_text()) if params_file.exists() else {}
    return int(((params or {}).get("evaluate") or {}).get("grasp", {}).get("min_fingers", GRASP_BEFORE_PARAMS.min_fingers))


def count_falls(rows: list[dict], fingers_needed: int, drop_m: float) -> dict:
    """Among evaluation rows, those whose object ended more than ``drop_m`` (m) below its start."""
    falls = [r for r in rows if float(r["grasp_lift_m"]) < -drop_m]
    gripped = [r for r in falls if int(r["grasp_fingers_in_contact_after_close"]) >= fingers_needed]
    return {
        "episodes": len(rows),
        "fell_off_table": len(falls),
        "gripped_then_fell": len(gripped),
        "pushed_off": len(falls) - len(gripped),
        "successes_among_falls": sum(r["grasp_success"] == "True" for r in falls),
        "by_policy": dict(sorted(collections.Counter(r["policy"] for r in falls).items())),
        "gripped_then_fell_by_object": dict(sorted(collections.Counter(r["object_id"] for r in gripped).items())),
        "lowest_lift_m": round(min((float(r["grasp_lift_m"]) for r in falls), default=0.0), 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders holding metrics/eval_episodes.csv")
    parser.add_argument("--drop-m", type=float, default=0.5,
                        help="how far below its start (m) an object counts as off the table (default 0.5: lower than "
                             "any object can come to rest on it)")
    args = parser.parse_args()
    per_run = {}
    for run_dir in args.runs:
        rows = [r for r in read_run_episodes(run_dir) if r.get("grasp_lift_m")]
        per_run[run_dir.name] = count_falls(rows, min_fingers(run_dir), args.drop_m)
    total = {key: sum(run[key] for run in per_run.values())
             for key in ("episodes", "fell_off_table", "gripped_then_fell", "successes_among_falls")}
    print(json.dumps({"drop_m": args.drop_m, "total": total, "runs": per_run}, indent=1))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # a missing file: one line, exit 2
