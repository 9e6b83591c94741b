"""A markdown table of ``ladder_state_sac.py`` runs: the final validation of each run, then the mean over seeds (± the
95 % t half-width, from two seeds on) per value of ``--by`` (default ``symmetric_target``), from the runs' JSON files
alone.

    python benchmarks/ladder_table.py results/symmetric-target-ladder/*.json
    python benchmarks/ladder_table.py --by reward --baselines results/euler-seam-ladder/baselines.json \
        results/euler-seam-ladder/*-s*.json

``--baselines``: a ``ladder_baselines.py`` file; its do-nothing, blind and oracle rows, on the same episodes, go
under the runs (basic columns only). ``--compare A:B`` (repeatable): per pair of ``--by`` values, the difference of the means
(A − B) and Welch's two-sided p over their seeds (``dqpipe.report.statistics.welch_p``; "–" where neither varies).

``--footprint --near-jump`` runs (every run given) get the columns below; other runs the basic ones (``BASIC``).

Angles are to the nearest equivalent grasp (radians), so the two targets are measured alike; linear errors in mm.
``list``: the evaluate stage's 50 episodes (``near``: its episodes within 0.1 rad of a jump of the home target);
``turned``: its n-fold episodes turned to within 0.1 rad of a jump.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dqpipe.report.statistics import welch_p
from dqpipe.stats import interval

COLUMNS = (
    ("list: linear mm", lambda v: 1000 * v["linear_error_m"]),
    ("list: angle rad", lambda v: v["angle_error_equivalent_rad"]),
    ("list, near a jump: angle rad", lambda v: v["near_jump"]["angle_error_equivalent_rad"]),
    ("list, elsewhere: angle rad", lambda v: v["elsewhere"]["angle_error_equivalent_rad"]),
    ("turned to a jump: linear mm", lambda v: 1000 * v["turned_near_jump"]["linear_error_m"]),
    ("turned to a jump: angle rad", lambda v: v["turned_near_jump"]["angle_error_equivalent_rad"]),
)


BASIC = (
    ("linear mm", lambda v: 1000 * v["linear_error_m"]),
    ("angle rad (geodesic)", lambda v: v["angle_error_rad"]),
    ("success within 20 mm", lambda v: v["success_20mm"]),
)


def near_jump_run(run: dict) -> bool:
    return bool(run.get("footprint")) and "turned_near_jump" in run["validation"][-1]


BASELINES = {"do_nothing": "do nothing (stays home)", "blind": "blind (one fixed pose)", "oracle": "scripted oracle"}


def table(runs: list[dict], by: str = "symmetric_target", baselines: dict | None = None,
          compare: tuple[tuple[str, str], ...] = ()) -> str:
    columns = COLUMNS if all(near_jump_run(run) for run in runs) else BASIC
    if baselines is not None and columns is not BASIC:
        raise ValueError("baselines have the basic columns only: leave out --baselines for --footprint --near-jump runs")
    final = [(run, run["validation"][-1]) for run in runs]
    head = [by.replace("_", " "), "seed", "steps", *(name for name, _ in columns)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run, last in sorted(final, key=lambda pair: (str(pair[0][by]), pair[0]["seed"])):
        cells = [str(run[by]), str(run["seed"]), str(last["step"])]
        lines.append("| " + " | ".join(cells + [f"{value(last):.3f}" for _, value in columns]) + " |")
    groups = {group: [last for run, last in final if str(run[by]) == group]
              for group in sorted({str(run[by]) for run in runs})}
    for group, chosen in groups.items():
        cells = [f"**{group}, mean of {len(chosen)}**", "", ""]
        for _, value in columns:
            summary = interval([value(last) for last in chosen])
            cells.append(f"{summary['mean']:.3f} ± {summary['ci95_high'] - summary['mean']:.3f}" if summary["n"] > 1
                         else f"{summary['mean']:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    for a, b in compare:
        values = {group: groups.get(group, []) for group in (a, b)}
        if min(len(chosen) for chosen in values.values()) < 2:
            raise ValueError(f"--compare {a}:{b} needs two seeds or more of each ({by} values: {', '.join(groups)})")
        cells = [f"*{a} − {b} (Welch p)*", "", ""]
        for _, value in columns:
            left, right = ([value(last) for last in values[group]] for group in (a, b))
            p = welch_p(left, right)
            cells.append(f"{np.mean(left) - np.mean(right):+.3f} (p {'–' if np.isnan(p) else f'{p:.2g}'})")
        lines.append("| " + " | ".join(cells) + " |")
    for name, label in BASELINES.items() if baselines is not None else ():
        summary = baselines["baselines"][name]
        cells = [f"*{label}*", "", ""] + [f"{value(summary):.3f}" for _, value in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("runs", nargs="+", type=Path, help="ladder_state_sac.py --out files")
    parser.add_argument("--by", default="symmetric_target", help="the run field to group by (e.g. reward)")
    parser.add_argument("--baselines", type=Path, default=None, help="a ladder_baselines.py --out file")
    parser.add_argument("--compare", action="append", default=[], metavar="A:B",
                        help="a pair of --by values to compare (repeat for more)")
    args = parser.parse_args()
    try:
        print(table_of_files(args.runs, args.by, args.baselines, args.compare))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


def read_json(path: Path, benchmark: str, hint: str = "") -> dict:
    """The JSON object ``path`` holds, which ``benchmark`` (``ladder_state_sac``, ``ladder_baselines``) wrote; a
    ValueError that names the path and the fix otherwise."""
    try:
        content = json.loads(path.read_text())
    except OSError as error:
        raise ValueError(f"{path}: {error.strerror.lower()}: give a {benchmark}.py --out file") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not JSON ({error.msg}): give a {benchmark}.py --out file") from None
    if not isinstance(content, dict) or content.get("benchmark") != benchmark:
        raise ValueError(f"{path}: not {benchmark}.py output{hint}")
    return content


def table_of_files(run_paths: list[Path], by: str, baselines_path: Path | None, compare: list[str]) -> str:
    """:func:`table` of the files; a ValueError (one line) for a file or an option it cannot use."""
    runs = [read_json(path, "ladder_state_sac", " (a baselines file goes to --baselines)") for path in run_paths]
    baselines = read_json(baselines_path, "ladder_baselines") if baselines_path else None
    episodes = {run["episodes"] for run in runs} | ({baselines["episodes"]} if baselines else set())
    if len(episodes) > 1:
        raise ValueError(f"the runs and baselines validate on different episode counts {sorted(episodes)}: compare "
                         "like with like")
    unusable = [str(path) for path, run in zip(run_paths, runs) if by not in run]
    if unusable:
        raise ValueError(f"no {by!r} in {', '.join(unusable)}: pass --by a field of ladder_state_sac.py's JSON")
    pairs = tuple(tuple(pair.split(":")) for pair in compare)
    if any(len(pair) != 2 for pair in pairs):
        raise ValueError(f"--compare takes A:B pairs of {by} values, got {' '.join(compare)}")
    return table(runs, by, baselines, pairs)


if __name__ == "__main__":
    raise SystemExit(main())
