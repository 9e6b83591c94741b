"""One run's report (the DVC ``report`` stage): ``report.md`` and ``figures/*.png``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


from dqpipe.io import atomic_dir
from dqpipe.report.figures import FIGURES, plot_grasp_success, plot_table_iii, plot_training_reward, plot_validation
from dqpipe.report.inputs import TRAINING_STAGES, policy_sections, read_evaluation, read_json, read_training_curve, read_validation
from dqpipe.report.markdown import DEFAULT_PARAMS_SECTIONS, params_as_dict, render_report_markdown
from dqpipe.report.provenance import git_revision, lock_hashes

# ---------------------------------------------------------------------------------------------------------------
# Entry points.

def build_report(metrics_dir: Path, out_dir: Path, params, *, repo_root: Path = Path("."),
                 lock_path: Path | None = None, smoothing_window: int = 20,
                 params_sections: Sequence[str] = DEFAULT_PARAMS_SECTIONS, figures_subdir: str = "figures") -> Path:
    """Write ``out_dir/report.md`` and ``out_dir/<figures_subdir>/*.png`` atomically; return the report path.

    ``params``: the validated ``Params`` (or a parsed params mapping) the run used; ``smoothing_window``:
    episodes in Fig. 3's rolling mean. Every input is read before anything is written, so a missing metrics
    file raises AssetError (naming the stage to run) and leaves an older report untouched.
    """
    metrics_dir, out_dir = Path(metrics_dir), Path(out_dir)
    metrics = read_evaluation(metrics_dir)
    curve = read_training_curve(metrics_dir)
    validations = {s: read_validation(metrics_dir, s) for s in TRAINING_STAGES}
    summaries = {s: read_json(metrics_dir / s / "summary.json", s) for s in TRAINING_STAGES}
    params_dict = params_as_dict(params)
    revision = git_revision(repo_root)
    hashes = lock_hashes(lock_path if lock_path is not None else Path(repo_root) / "dvc.lock", metrics_dir / "eval.json")
    text = render_report_markdown(metrics, summaries, params_dict, revision=revision, hashes=hashes,
                                  params_sections=params_sections, figures_subdir=figures_subdir)
    with atomic_dir(out_dir) as tmp:
        figures = tmp / figures_subdir
        figures.mkdir(parents=True)
        plot_training_reward({metrics["reward"]: [curve]}, figures / FIGURES["training_reward"], window=smoothing_window)
        plot_table_iii({metrics["reward"]: {p: s["reach"] for p, s in policy_sections(metrics).items()}},
                       figures / FIGURES["table_iii"])
        plot_grasp_success(metrics, figures / FIGURES["grasp_success"])
        plot_validation(validations, curve.finetune_start_step, figures / FIGURES["validation"])
        (tmp / "report.md").write_text(text)
    return out_dir / "report.md"
