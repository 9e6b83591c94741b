"""DVC stage `finetune`: SAC from the pre-trained agent (weights, optimizers, entropy coefficient) on the YCB subset."""

from dqpipe.cli import run_stage
from dqpipe.config import Params

PATHS = {"scene_dir": "data/scene", "objects_manifest": "data/ycb/objects.json", "pretrain_dir": "models/pretrain",
         "run_dir": "models/finetune", "metrics_dir": "metrics/finetune"}


def main(params: Params, paths) -> None:
    # Imported here, after the params are validated: bad params fail fast, before PyBullet or torch load.
    from dqpipe.learn.train import RunPaths, TrainingRun, pretrained_inputs

    init_model, init_replay_buffer = pretrained_inputs(paths.pretrain_dir, params.finetune.keep_replay_buffer)
    TrainingRun(params, "finetune", RunPaths(paths.run_dir, paths.metrics_dir), scene_dir=paths.scene_dir,
                objects_manifest=paths.objects_manifest, init_model=init_model,
                init_replay_buffer=init_replay_buffer).run()


if __name__ == "__main__":
    raise SystemExit(run_stage(main, PATHS, "Fine-tune the pre-trained SAC agent on the YCB subset."))
