"""DVC stage `evaluate`: the fine-tuned agent beside its baselines and its camera check, on fixed episode lists."""

from dqpipe.cli import run_stage
from dqpipe.config import SUCCESS_RADIUS_M, Params

PATHS = {"scene_dir": "data/scene", "objects_manifest": "data/ycb/objects.json",
         "model": "models/finetune/best_model.zip", "metrics_dir": "metrics"}


def main(params: Params, paths) -> None:
    # Imported here, after the params are validated: bad params fail fast, before PyBullet or torch load.
    from dqpipe.evaluate import evaluate_agent
    from dqpipe.io import write_json_atomic
    from dqpipe.stats import success_key
    from dqpipe.tables import write_rows_csv

    metrics, per_object, rows = evaluate_agent(params, paths.model, scene_dir=paths.scene_dir,
                                               objects_manifest=paths.objects_manifest)
    write_rows_csv(paths.metrics_dir / "eval_episodes.csv", rows)
    write_json_atomic(paths.metrics_dir / "eval_per_object.json", per_object)
    write_json_atomic(paths.metrics_dir / "eval.json", metrics)
    reach, grasp = metrics["reach"], metrics["grasp"]
    blind = metrics["baselines"]["blind"]["reach"]
    shuffled = metrics["ablation"]["shuffled_images"]["reach"]
    print(f"evaluate: {metrics['episodes']} episodes: final error {reach['linear_error_m']['mean']:.3f} m / "
          f"{reach['angle_error_rad']['mean']:.3f} rad, success@{round(SUCCESS_RADIUS_M * 1000)}mm "
          f"{reach[success_key(SUCCESS_RADIUS_M)]:.2f}, grasp {grasp['success_rate']:.2f}; blind "
          f"{blind['linear_error_m']['mean']:.3f} m / {blind['angle_error_rad']['mean']:.3f} rad; shuffled images "
          f"{shuffled['linear_error_m']['mean']:.3f} m")


if __name__ == "__main__":
    raise SystemExit(run_stage(main, PATHS, "Evaluate the fine-tuned agent on the fixed episode list."))
