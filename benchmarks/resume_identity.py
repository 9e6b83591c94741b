"""Is a killed and resumed stage the same run as one never stopped? A real kill at a real budget (JSON).

Runs ``stages/pretrain.py`` twice from the same params into two folders under ``--work-dir``: once to the end,
and once killed with SIGKILL as soon as a checkpoint at or past ``--kill-at-step`` exists (validations checkpoint
mid-episode), then started again with the same command, which resumes it. Prints whether the two runs' training
and validation CSVs, best checkpoint and final weights are identical, byte for byte. Run from the repository root
after ``dvc repro scene``, with a params file of the budget to check, e.g. the learning configuration cut short:
    cp params.yaml /tmp/p.yaml && python -m dqpipe.profile learn --params /tmp/p.yaml \\
        --set pretrain.steps=600 pretrain.eval_every=250 pretrain.eval_episodes=10 sac.learning_starts=100 \\
        sac.aux_snapshots=100 sac.buffer_size=2000
    python benchmarks/resume_identity.py --params /tmp/p.yaml --kill-at-step 250
"""

import argparse
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

from dqpipe.cli import exit_status
from dqpipe.learn.checkpoint import latest_checkpoint

ROOT = Path(__file__).resolve().parents[1]
# Each run keeps its unfinished work beside its own run folder, not in a shared $DQPIPE_WORK_DIR.
STAGE_ENV = {k: v for k, v in os.environ.items() if k != "DQPIPE_WORK_DIR"}
COMPARED = ("metrics/pretrain/episodes.csv", "metrics/pretrain/validation.csv", "models/pretrain/best.json")


def stage_command(params: Path, root: Path) -> list[str]:
    return [sys.executable, str(ROOT / "stages" / "pretrain.py"), "--params", str(params),
            "--scene-dir", str(ROOT / "data" / "scene"), "--objects-manifest", str(ROOT / "data" / "ycb" / "objects.json"),
            "--run-dir", str(root / "models" / "pretrain"), "--metrics-dir", str(root / "metrics" / "pretrain")]


def checkpoint_step(root: Path) -> int:
    """The step of the newest checkpoint of the unfinished run under ``root`` (0 if none yet)."""
    steps = [found[1]["steps"] for run in (root / "models" / ".pretrain.work").glob("*/run")
             if (found := latest_checkpoint(run / "checkpoint")) is not None]
    return max(steps, default=0)


def run_to_end(params: Path, root: Path, log) -> None:
    returncode = subprocess.run(stage_command(params, root), stdout=log, stderr=subprocess.STDOUT, env=STAGE_ENV).returncode
    if returncode:
        raise SystemExit(f"the pretrain stage in {root} failed (exit {returncode}): its output is in {log.name}")


def run_killed(params: Path, root: Path, kill_at_step: int, log) -> int:
    """Start the stage, SIGKILL it once a checkpoint at or past ``kill_at_step`` exists; return that step."""
    process = subprocess.Popen(stage_command(params, root), stdout=log, stderr=subprocess.STDOUT, env=STAGE_ENV,
                               start_new_session=True)
    while process.poll() is None:
        step = checkpoint_step(root)
        if step >= kill_at_step:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            return step
        time.sleep(0.5)
    raise SystemExit(f"the stage ended (exit {process.returncode}) before a checkpoint at step {kill_at_step}: "
                     f"give a --kill-at-step below pretrain.steps, at or after a validation (see {log.name})")


def weights_digest(model_zip: Path) -> str:
    """sha256 of the policy's weights in an SB3 zip (the zip itself also holds the save time)."""
    with zipfile.ZipFile(model_zip) as archive:
        return hashlib.sha256(archive.read("policy.pth")).hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params", type=Path, required=True, help="the params file of the run to check")
    parser.add_argument("--kill-at-step", type=int, required=True, help="kill at the first checkpoint at or past this step")
    parser.add_argument("--work-dir", type=Path, default=Path("/tmp/dqpipe-resume-identity"))
    args = parser.parse_args()
    if not args.params.exists():
        raise SystemExit(f"{args.params} not found: make one with `python -m dqpipe.profile ... --params {args.params}`")
    uninterrupted, resumed = args.work_dir / "uninterrupted", args.work_dir / "resumed"
    for root in (uninterrupted, resumed):
        if root.exists():
            raise SystemExit(f"{root} exists: remove {args.work_dir} or give another --work-dir")
        root.mkdir(parents=True)
    timings = {}
    with (args.work_dir / "stages.log").open("w") as log:
        started = time.perf_counter()
        run_to_end(args.params, uninterrupted, log)
        timings["uninterrupted_s"] = round(time.perf_counter() - started, 1)
        started = time.perf_counter()
        killed_at = run_killed(args.params, resumed, args.kill_at_step, log)
        run_to_end(args.params, resumed, log)
        timings["killed_and_resumed_s"] = round(time.perf_counter() - started, 1)
    identical = {name: (uninterrupted / name).read_bytes() == (resumed / name).read_bytes() for name in COMPARED}
    for name in ("best_model.zip", "final_model.zip"):
        digests = {weights_digest(root / "models" / "pretrain" / name) for root in (uninterrupted, resumed)}
        identical[f"models/pretrain/{name}: policy.pth"] = len(digests) == 1
    summary = json.loads((resumed / "metrics" / "pretrain" / "summary.json").read_text())
    print(json.dumps({"params": str(args.params), "killed_at_checkpoint_step": killed_at,
                      "resumed_from_step": summary["resumed_from_step"], "steps": summary["steps"],
                      "identical": identical, "all_identical": all(identical.values()), **timings}, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
