"""The evaluate stage with one worker process and with several: wall time, and whether the rows are the same (JSON).

Every evaluation episode runs in an env of its own, so ``workers`` processes can run them at once
(``dqpipe.workers.job_executor``). This evaluates one agent (``--model``, or an untrained agent of the
params, saved to a temporary folder: its weights do not change what an episode costs, only where it ends)
``--rounds`` times with ``workers: 1`` and ``--workers``, alternating, on the same episodes, and
reports each one's median wall time and their ratio, and whether every row of every round was the same. Run from
the repository root after ``dvc repro scene``:
    python benchmarks/evaluation_workers.py [--workers N] [--rounds R] [--model PATH] [--set KEY=VALUE ...]
"""

import argparse
import contextlib
import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from dqpipe.cli import add_scene_options, exit_status
from dqpipe.profile import params_with

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2, help="the other setting of workers (0: one per CPU)")
    parser.add_argument("--rounds", type=int, default=3, help="evaluations per setting, alternating")
    parser.add_argument("--model", type=Path, help="a saved agent (default: an untrained one of the params)")
    add_scene_options(parser, ROOT, "evaluate.episodes=5")
    args = parser.parse_args()
    params = params_with(args.params, args.assignments)

    from dqpipe.evaluate import evaluate_agent
    from dqpipe.workers import worker_count

    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None:
            from dqpipe.env import ReachEnv
            from dqpipe.learn.agent import make_agent

            env = ReachEnv(params=params, privileged=params.sac.asymmetric, scene_dir=args.scene_dir,
                           objects_manifest=args.objects_manifest)
            model = Path(tmp) / "untrained.zip"
            make_agent(env, params.sac, params.seed).save(model)
            env.close()
        settings = {"one": 1, "several": args.workers}
        seconds: dict[str, list[float]] = {name: [] for name in settings}
        rows_seen = []
        for _ in range(args.rounds):
            for name, workers in settings.items():
                run_params = dataclasses.replace(params, workers=workers)
                started = time.perf_counter()
                with contextlib.redirect_stdout(sys.stderr):  # the stage's progress lines: stdout is this JSON's
                    _, _, rows = evaluate_agent(run_params, model, scene_dir=args.scene_dir,
                                                objects_manifest=args.objects_manifest)
                seconds[name].append(round(time.perf_counter() - started, 2))
                rows_seen.append(json.dumps(rows, default=str))  # NaN equals NaN here, unlike in a dict
    medians = {name: statistics.median(values) for name, values in seconds.items()}
    print(json.dumps({
        "episodes_per_list": params.evaluate.episodes, "rows": len(rows),
        "workers": {"one": 1, "several": worker_count(args.workers, len(rows))},
        "seconds": seconds, "median_seconds": medians,
        "speedup": round(medians["one"] / medians["several"], 3),
        "rows_identical": all(rows == rows_seen[0] for rows in rows_seen),
        "model": "untrained" if args.model is None else str(args.model),
    }, indent=1))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
