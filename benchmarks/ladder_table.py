"""A markdown table of ``ladder_state_sac.py --footprint --near-jump`` runs: the final validation of each run, then
the mean over seeds (± the 95 % t half-width, from two seeds on) per ``env.symmetric_target``, from the runs' JSON files alone.

    python benchmarks/ladder_table.py results/symmetric-target-ladder/*.json

Angles are to the nearest equivalent grasp (radians), so the two targets are measured alike; linear errors in mm.
``list``: the evaluate stage's 50 episodes (``near``: its episodes within 0.1 rad of a jump of the home target);
``turned``: its n-fold episodes turned to within 0.1 rad of a jump.
"""

import argparse
import json
import sys
from pathlib import Path

from dqpipe.stats import interval

COLUMNS = (
    ("list: linear mm", lambda v: 1000 * v["linear_error_m"]),
    ("list: angle rad", lambda v: v["angle_error_equivalent_rad"]),
    ("list, near a jump: angle rad", lambda v: v["near_jump"]["angle_error_equivalent_rad"]),
    ("list, elsewhere: angle rad", lambda v: v["elsewhere"]["angle_error_equivalent_rad"]),
    ("turned to a jump: linear mm", lambda v: 1000 * v["turned_near_jump"]["linear_error_m"]),
    ("turned to a jump: angle rad", lambda v: v["turned_near_jump"]["angle_error_equivalent_rad"]),
)


def table(runs: list[dict]) -> str:
    final = [(run, run["validation"][-1]) for run in runs]
    head = ["symmetric target", "seed", "steps", *(name for name, _ in COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run, last in sorted(final, key=lambda pair: (pair[0]["symmetric_target"], pair[0]["seed"])):
        cells = [run["symmetric_target"], str(run["seed"]), str(last["step"])]
        lines.append("| " + " | ".join(cells + [f"{value(last):.3f}" for _, value in COLUMNS]) + " |")
    for target in sorted({run["symmetric_target"] for run in runs}):
        chosen = [last for run, last in final if run["symmetric_target"] == target]
        cells = [f"**{target}, mean of {len(chosen)}**", "", ""]
        for _, value in COLUMNS:
            summary = interval([value(last) for last in chosen])
            half = summary["ci95_high"] - summary["mean"]
            cells.append(f"{summary['mean']:.3f} ± {half:.3f}" if summary["n"] > 1 else f"{summary['mean']:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("runs", nargs="+", type=Path, help="ladder_state_sac.py --out files")
    args = parser.parse_args()
    runs = [json.loads(path.read_text()) for path in args.runs]
    unusable = [str(path) for path, run in zip(args.runs, runs)
                if not run.get("footprint") or "turned_near_jump" not in run["validation"][-1]]
    if unusable:
        print(f"error: not a --footprint --near-jump run: {', '.join(unusable)}", file=sys.stderr)
        return 2
    print(table(runs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
