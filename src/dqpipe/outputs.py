"""Checks that the pipeline's outputs exist and hold their documented keys (the shortened CI run).

It checks shapes of the results, not that the agent learned: ``python -m dqpipe.outputs``
exits 1 with one line per problem, 0 when every output is in place.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

REQUIRED_FILES = (
    "data/ycb/raw/manifest.json",
    "data/robotiq/raw/manifest.json",
    "data/scene/robot.urdf",
    "data/scene/robot.json",
    "plots/scene/scene.png",
    "plots/scene/wrist_grey.png",
    "plots/scene/front_depth.png",
    "models/pretrain/best_model.zip",
    "models/pretrain/final_model.zip",
    "models/finetune/best_model.zip",
    "models/finetune/final_model.zip",
    "metrics/pretrain/validation.csv",
    "metrics/finetune/validation.csv",
    "reports/report.md",
    "reports/figures/training_reward.png",
    "reports/figures/table_iii.png",
    "reports/figures/grasp_success.png",
)

JSON_KEYS = {
    "data/ycb/objects.json": ["objects"],
    "data/scene/scene.json": ["fk_max_error_m", "resting", "previews"],
    "metrics/eval_per_object.json": ["train.agent", "train.oracle", "train.do_nothing", "train.blind",
                                     "train.shuffled_images", "held_out.agent", "held_out.blind"],
    "metrics/pretrain/summary.json": ["steps", "best.success_pose", "best.linear_error_m"],
    "metrics/finetune/summary.json": ["steps", "best.success_pose", "best.linear_error_m"],
    "metrics/eval.json": [
        "episodes",
        "run.reward",
        "run.seed",
        "reach.linear_error_m.mean",
        "reach.angle_error_rad.mean",
        "reach.euler_error_rad.mean",
        "reach.angle_error_equivalent_rad.mean",
        "reach.success_10mm",
        "reach.success_20mm",
        "reach.success_50mm",
        "grasp.success_rate",
        "oracle.reach.linear_error_m.mean",
        "oracle.grasp.success_rate",
        "held_out.reach.linear_error_m.mean",
        "held_out.reach.angle_error_rad.mean",
        "held_out.reach.success_20mm",
        "held_out.grasp.success_rate",
        "blind_pose.position_m",
        "baselines.do_nothing.reach.linear_error_m.mean",
        "baselines.blind.reach.linear_error_m.mean",
        "baselines.blind.reach.angle_error_rad.mean",
        "baselines.blind.grasp.success_rate",
        "ablation.shuffled_images.reach.linear_error_m.mean",
        "ablation.shuffled_images.reach.angle_error_rad.mean",
        "held_out.baselines.do_nothing.reach.linear_error_m.mean",
        "held_out.baselines.blind.reach.linear_error_m.mean",
    ],
}

CSV_COLUMNS = {
    "metrics/pretrain/episodes.csv": ["step", "return", "linear_error_m", "angle_error_rad"],
    "metrics/finetune/episodes.csv": ["step", "return", "linear_error_m", "angle_error_rad"],
    "metrics/pretrain/validation.csv": ["step", "mean_return", "linear_error_m", "angle_error_rad"],
    "metrics/finetune/validation.csv": ["step", "mean_return", "linear_error_m", "angle_error_rad"],
    "metrics/eval_episodes.csv": ["policy", "split", "episode_seed", "object_id", "linear_error_m", "angle_error_rad",
                                  "angle_error_equivalent_rad", "target_switch_margin_rad", "tcp_x_m", "tcp_qw",
                                  "target_x_m", "target_qw", "grasp_success"],
}


def _lookup(data, dotted: str):
    for part in dotted.split("."):
        if not isinstance(data, dict) or part not in data:
            raise KeyError(dotted)
        data = data[part]
    return data


def problems(root: Path = Path(".")) -> list[str]:
    """Every missing output or key, one line each."""
    found = []
    for name in REQUIRED_FILES:
        if not (root / name).is_file() or (root / name).stat().st_size == 0:
            found.append(f"missing or empty: {name}")
    for name, keys in JSON_KEYS.items():
        path = root / name
        if not path.is_file():
            found.append(f"missing: {name}")
            continue
        data = json.loads(path.read_text())
        for key in keys:
            try:
                _lookup(data, key)
            except KeyError:
                found.append(f"{name}: no key {key}")
    for name, columns in CSV_COLUMNS.items():
        path = root / name
        if not path.is_file():
            found.append(f"missing: {name}")
            continue
        with path.open() as handle:
            reader = csv.DictReader(handle)
            rows = list(reader)
            header = reader.fieldnames or []
        found.extend(f"{name}: no column {c}" for c in columns if c not in header)
        if not rows:
            found.append(f"{name}: no rows")
    return found


def main() -> int:
    found = problems()
    for line in found:
        print(f"error: {line}", file=sys.stderr)
    if not found:
        print("outputs: every documented output and key is present")
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
