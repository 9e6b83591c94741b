"""DVC stage `scene`: assemble the UR5e + Robotiq 3F, check the scene, write data/scene/ and previews."""

from dqpipe.cli import run_stage
from dqpipe.config import Params

PATHS = {"robotiq_raw": "data/robotiq/raw", "objects_manifest": "data/ycb/objects.json", "out_dir": "data/scene",
         "previews_dir": "plots/scene"}


def main(params: Params, paths) -> None:
    # Imported here, after the params are validated: bad params fail fast, before PyBullet or torch load.
    from dqpipe.scene import build_scene

    manifest = build_scene(params, robotiq_root=paths.robotiq_raw, objects_manifest=paths.objects_manifest,
                           out_dir=paths.out_dir, previews_dir=paths.previews_dir)
    print(f"scene: FK max error {manifest['fk_max_error_m']:.2e} m / {manifest['fk_max_error_rad']:.2e} rad; "
          f"previews in {paths.previews_dir}/")


if __name__ == "__main__":
    raise SystemExit(run_stage(main, PATHS, "Build and check the robot and the scene."))
