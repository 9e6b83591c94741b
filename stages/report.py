"""DVC stage `report`: figures and reports/report.md from metrics files only."""

from dqpipe.cli import run_stage
from dqpipe.config import Params

PATHS = {"metrics_dir": "metrics", "out_dir": "reports", "lock": "dvc.lock"}


def main(params: Params, paths) -> None:
    # Imported here, after the params are validated: bad params fail fast, before matplotlib loads.
    from pathlib import Path

    from dqpipe.report import build_report

    path = build_report(paths.metrics_dir, paths.out_dir, params, repo_root=Path("."), lock_path=paths.lock)
    print(f"report: wrote {path} and {path.parent / 'figures'}/*.png")


if __name__ == "__main__":
    raise SystemExit(run_stage(main, PATHS, "Write reports/report.md and its figures from the metrics files."))
