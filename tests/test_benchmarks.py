"""The benchmarks run on a real (small) scene and print their JSON: a benchmark that rots goes unnoticed."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_training_runs_on_the_scene_and_prints_its_figures(scene_assets):
    """Tiny sizes: the figures mean nothing here, only that (a), (b), (c) and the projection are all measured.
    Regression: it wrapped ``objects.pretrain`` (a tuple of ids) in another tuple and failed on any scene."""
    pretrain, *_ = scene_assets.object_ids
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_training.py"),
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--env-steps", "6", "--train-steps", "6", "--warmup-steps", "1", "--validation-episodes", "1",
         "--set", f"objects.pretrain={pretrain}", f"objects.train=[{','.join(scene_assets.object_ids)}]",
         "objects.held_out=[]", "scene.camera_resolution=32", "sac.batch_size=8", "sac.torch_threads=1",
         "finetune.warmup_steps=8"],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    for key in ("env_step_ms", "minimal_scene_step_ms", "training_step_ms", "validation_episode_s"):
        assert report[key] > 0, key
    assert report["updates_timed"] > 0
    assert report["params"]["resolution"] == 32
    assert report["projected_full_run_min"]["total"] > 0
    assert report["machine"]["compute"]["precision"] in ("bf16", "fp32")  # a timing means little without its machine
