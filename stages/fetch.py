"""DVC stage `fetch`: download the YCB scans and the Robotiq 3F description into data/*/raw/.

Point `assets.ycb_base_url` / `assets.robotiq_base_url` at file:// URLs to use an offline mirror.
"""


from dqpipe.cli import run_stage
from dqpipe.config import Params


PATHS = {"ycb_raw": "data/ycb/raw", "robotiq_raw": "data/robotiq/raw"}


def main(params: Params, paths) -> None:
    # Imported here, after the params are validated: bad params fail fast, before PyBullet or torch load.
    from dqpipe.assets.fetch import fetch_all

    fetch_all(params.assets, params.assets.object_ids(), paths.ycb_raw, paths.robotiq_raw)


if __name__ == "__main__":
    raise SystemExit(run_stage(main, PATHS, "Download and verify the YCB objects and the Robotiq 3F description."))
