"""The command line: ``python -m dqpipe.report aggregate ...``, ``... table ...`` and ``... per-object ...``."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from dqpipe.cli import exit_status
from dqpipe.config import REWARD_FORMS
from dqpipe.report.aggregate import build_aggregate, write_run_table
from dqpipe.report.inputs import load_run, read_exp_show, runs_from_exp_show
from dqpipe.report.per_object import METRICS, SPLITS, per_object_markdown
from dqpipe.report.targets import read_targets


def _window(text: str) -> int:
    """``--window``: episodes in the rolling mean, a whole number >= 1 (checked here, before any run is read)."""
    try:
        window = int(text)
    except ValueError:
        window = 0
    if window < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of episodes: pass a whole number >= 1, e.g. 20")
    return window


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dqpipe.report aggregate --runs DIR... [--experiments exp.json] [--targets FILE] --out DIR``, or
    ``python -m dqpipe.report table --runs DIR... --out table.csv``, or
    ``python -m dqpipe.report per-object --runs DIR... [--metric M] [--split S]`` (markdown on stdout)."""
    parser = argparse.ArgumentParser(prog="python -m dqpipe.report", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    agg = sub.add_parser("aggregate", help="Fig. 3 and Table III over several runs (seeds) per reward")
    agg.add_argument("--runs", nargs="*", default=[], type=Path, help="run folders, each holding metrics/ and params.yaml")
    agg.add_argument("--experiments", type=Path, help="output of `dvc exp show --json` (Table III only: no curves)")
    agg.add_argument("--out", type=Path, default=Path("reports/aggregate"))
    agg.add_argument("--window", type=_window, default=20, help="episodes in the rolling mean of Fig. 3")
    agg.add_argument("--band", choices=("minmax", "std"), default="minmax", help="band over seeds in Fig. 3")
    agg.add_argument("--videos", type=Path, help="a folder of evaluation GIFs (python -m dqpipe.video) to link from the report")
    agg.add_argument("--reward-form", choices=REWARD_FORMS, help="aggregate only the runs of this reward form")
    agg.add_argument("--targets", type=Path, help="a YAML list of targets to check (dqpipe.report.targets), e.g. "
                                                  "results/paper-budget/targets.yaml")
    tab = sub.add_parser("table", help="one row per run: errors beside blind, shuffled images and validation")
    tab.add_argument("--runs", nargs="+", type=Path, required=True, help="run folders, each holding metrics/ and params.yaml")
    tab.add_argument("--out", type=Path, required=True, help="the CSV to write")
    per = sub.add_parser("per-object", help="runs side by side per object (markdown on stdout), beside the baselines")
    per.add_argument("--runs", nargs="+", type=Path, required=True, help="run folders, each holding metrics/")
    per.add_argument("--metric", choices=tuple(METRICS), default="angle_error_rad")
    per.add_argument("--split", choices=SPLITS, default="train", help="the training or the held-out objects")
    args = parser.parse_args(argv)

    if args.command == "per-object":
        return exit_status(lambda: print(per_object_markdown(args.runs, args.metric, args.split)))

    if args.command == "table":
        def table() -> None:
            rows = write_run_table(args.runs, args.out)
            print(f"report: {len(rows)} runs -> {args.out}")

        return exit_status(table)

    def aggregate() -> None:
        targets = read_targets(args.targets) if args.targets is not None else ()  # a bad file fails before any run is read
        runs = [load_run(d) for d in args.runs]
        if args.experiments is not None:
            runs += runs_from_exp_show(read_exp_show(args.experiments))
        if args.reward_form is not None:
            runs = [r for r in runs if r.reward_form == args.reward_form]
        path = build_aggregate(runs, args.out, smoothing_window=args.window, band=args.band, videos_dir=args.videos,
                               targets=targets)
        print(f"report: {len(runs)} runs -> {path}")

    return exit_status(aggregate)


