"""DVC stage `pretrain`: SAC on the reach env with the pre-training object(s), `objects.pretrain`."""

from dqpipe.cli import run_stage
from dqpipe.config import Params

PATHS = {"scene_dir": "data/scene", "objects_manifest": "data/ycb/objects.json", "run_dir": "models/pretrain",
         "metrics_dir": "metrics/pretrain"}


def main(params: Params, paths) -> None:
    # Imported here, after the params are validated: bad params fail fast, before PyBullet or torch load.
    from dqpipe.learn.train import RunPaths, TrainingRun

    TrainingRun(params, "pretrain", RunPaths(paths.run_dir, paths.metrics_dir), scene_dir=paths.scene_dir,
                objects_manifest=paths.objects_manifest).run()


if __name__ == "__main__":
    raise SystemExit(run_stage(main, PATHS, "Pre-train SAC on the objects.pretrain objects."))
