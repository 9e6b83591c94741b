"""A grid's targets checked from its runs' metrics files: the report's targets table, never typed by hand."""

from __future__ import annotations

import json

import pytest

from dqpipe.errors import ConfigError
from dqpipe.report import load_run, main
from dqpipe.report.configurations import group_runs
from dqpipe.report.targets import Target, check_targets, read_targets, targets_markdown
from test_report import write_six_runs

TARGETS_YAML = """
- reward_form: eq9
  reward: dq
  seeds: 3
  measures:
    linear_error_m: {at_most: 0.25}
    angle_error_rad: {at_most: 0.6}
    grasp_success_rate: {at_least: 0.9}
    wall_time_s: {at_most: 300}
- reward_form: eq9
  reward: euler
  seeds: 5
  measures:
    linear_error_m: {at_most: 0.05}
- reward_form: progress
  reward: dq
  measures:
    linear_error_m: {at_most: 0.02}
"""

EPISODES = """policy,split,episode,object_id,linear_error_m,angle_error_rad
agent,train,0,a,0.01,0.05
agent,train,1,a,0.03,0.20
agent,train,2,b,0.30,0.01
agent,train,3,b,0.10,0.50
blind,train,0,a,0.01,0.01
agent,held_out,0,c,0.01,0.01
"""


def test_targets_are_checked_on_the_mean_over_runs_with_each_run_and_its_episodes(tmp_path):
    dirs = write_six_runs(tmp_path / "runs")
    (dirs[0] / "metrics" / "eval_episodes.csv").write_text(EPISODES)  # dq seed 1
    path = tmp_path / "targets.yaml"
    path.write_text(TARGETS_YAML)
    targets = read_targets(path)
    assert targets[0] == Target("eq9", "dq", "linear_error_m", "at_most", 0.25, 3)
    results = check_targets(targets, group_runs([load_run(d) for d in dirs]))
    by = {(r["reward"], r["measure"]): r for r in results if r["reward_form"] == "eq9"}
    # By hand (test_report's six runs): DQ linear 0.1/0.2/0.3 -> 0.2, angle 0.5/0.7/0.9 -> 0.7, grasp 0.5/0.75/1 ->
    # 0.75; each run's wall time 100 + 100 (training summaries) + 12.5 (evaluation) = 212.5 s.
    assert by["dq", "linear_error_m"]["mean"] == pytest.approx(0.2) and by["dq", "linear_error_m"]["met"]
    assert [r["value"] for r in by["dq", "linear_error_m"]["runs"]] == pytest.approx([0.1, 0.2, 0.3])
    assert by["dq", "angle_error_rad"]["mean"] == pytest.approx(0.7) and not by["dq", "angle_error_rad"]["met"]
    assert by["dq", "grasp_success_rate"]["mean"] == pytest.approx(0.75) and not by["dq", "grasp_success_rate"]["met"]
    assert by["dq", "wall_time_s"]["mean"] == pytest.approx(212.5) and by["dq", "wall_time_s"]["met"]
    # The agent's training episodes only (not blind's, not the held-out objects'): all but 0.30 m are <= 0.25 m;
    # the runs without the file have no count.
    assert [r["episodes_within"] for r in by["dq", "linear_error_m"]["runs"]] == [(3, 4), None, None]
    assert by["dq", "angle_error_rad"]["runs"][0]["episodes_within"] == (4, 4)  # 0.05, 0.20, 0.01, 0.50 <= 0.6
    assert by["euler", "linear_error_m"]["mean"] == pytest.approx(0.75) and not by["euler", "linear_error_m"]["met"]
    assert by["dq", "linear_error_m"]["enough_runs"] and not by["euler", "linear_error_m"]["enough_runs"]  # 3 of 5
    # A target whose reward form has no runs here is one row that says so (review: it vanished without a trace).
    [unmatched] = [r for r in results if r["reward_form"] == "progress"]
    assert unmatched["configuration"] is None and unmatched["runs"] == [] and not unmatched["met"]

    text = "\n".join(targets_markdown(results))
    # One run's count alone would read as the configuration's: a count is shown only where every run has one.
    assert "| DQ linear error ≤ 0.250 m | eq9 | 3 | 0.200 | 0.100 (seed 1), 0.200 (seed 2), 0.300 (seed 3) | — | met |" in text
    assert "| DQ grasp success ≥ 0.90 | eq9 | 3 | 0.75 |" in text and "| **missed** |" in text
    assert "| DQ wall time of one run ≤ 300 s | eq9 | 3 | 212 |" in text
    assert "| Euler linear error ≤ 0.050 m | eq9 | 3 of 5 | 0.750 |" in text
    assert "**missed** (on 3 of the 5 runs it asks for)" in text
    assert "| DQ linear error ≤ 0.020 m | progress: none here | 0 of 1 | n/a | — | — | no runs |" in text


def test_a_run_without_a_recorded_time_is_not_measured_rather_than_counted_as_zero(tmp_path):
    """Review: a training summary without ``wall_seconds`` (code before a357cde) added 0 s, so a wall-time target of
    300 s was "met" on the evaluation's 12.5 s alone."""
    dirs = write_six_runs(tmp_path / "runs")
    for d in dirs:
        summary = d / "metrics" / "pretrain" / "summary.json"
        summary.write_text(json.dumps({k: v for k, v in json.loads(summary.read_text()).items()
                                       if not k.startswith("wall_seconds")}))
    path = tmp_path / "targets.yaml"
    path.write_text("- {reward_form: eq9, reward: dq, seeds: 3, measures: {wall_time_s: {at_most: 300}}}\n")
    [result] = check_targets(read_targets(path), group_runs([load_run(d) for d in dirs]))
    assert result["runs"] == [] and not result["met"] and result["runs_of_reward"] == 3
    assert "| not measured: its runs do not record it |" in "\n".join(targets_markdown([result]))
    # table.csv keeps its documented partial sum (what is recorded).
    from dqpipe.report.aggregate import run_table_row
    assert run_table_row(dirs[0])["wall_time_s"] == pytest.approx(100.0 + 12.5)


def test_a_run_left_out_of_a_target_for_want_of_its_figure_is_said_to_be(tmp_path):
    """Review: with one DQ run's time not recorded, the row read "2 | 212 | ... | met" as if two runs were all."""
    dirs = write_six_runs(tmp_path / "runs")
    summary = dirs[0] / "metrics" / "pretrain" / "summary.json"
    summary.write_text(json.dumps({k: v for k, v in json.loads(summary.read_text()).items() if not k.startswith("wall")}))
    path = tmp_path / "targets.yaml"
    path.write_text("- {reward_form: eq9, reward: dq, seeds: 2, measures: {wall_time_s: {at_most: 300}}}\n")
    [result] = check_targets(read_targets(path), group_runs([load_run(d) for d in dirs]))
    assert [r["seed"] for r in result["runs"]] == [2, 3] and result["runs_of_reward"] == 3
    assert "| eq9 | 2 (1 more not measured) | 212 |" in "\n".join(targets_markdown([result]))


def test_the_module_docstring_s_example_is_a_valid_targets_file(tmp_path):
    import dqpipe.report.targets as targets_module
    example = targets_module.__doc__.split("::")[1].split("\n\n")[1]
    path = tmp_path / "example.yaml"
    path.write_text("\n".join(line[4:] for line in example.splitlines()) + "\n")
    targets = read_targets(path)
    assert len(targets) == 5 and {t.split for t in targets} == {"train", "held_out"}


@pytest.mark.parametrize("damage, line", [("agent\n", 3), ("agent,train,1,a,0.03,0.20agent,train,2,b,0.30,0.01,x\n", 3)],
                         ids=["cut-short", "run-together"])
def test_a_damaged_row_is_refused_even_where_the_filter_would_skip_it(tmp_path, damage, line):
    """Review: a row cut short before its policy cell failed the policy filter and vanished; one holding two rows ran
    together was read as the first."""
    from dqpipe.errors import AssetError
    from dqpipe.report.inputs import read_csv_columns
    lines = EPISODES.splitlines(keepends=True)
    path = tmp_path / "eval_episodes.csv"
    path.write_text("".join([lines[0], lines[1], damage, *lines[2:]]))
    with pytest.raises(AssetError, match=f"line {line} has (fewer|more) cells than its header: re-run `dvc repro evaluate`"):
        read_csv_columns(path, "evaluate", ("linear_error_m",), where={"policy": "agent", "split": "train"})


def test_experiments_from_dvc_exp_show_carry_their_wall_time():
    """Review: runs read from `dvc exp show --json` had no wall time, so every target of it read "no runs"."""
    from dqpipe.report.inputs import runs_from_exp_show
    summary = {"steps": 100, "wall_seconds": 1000.0}
    metrics = {"metrics/eval.json": {"data": {"reward": "dq", "seed": 1, "wall_seconds": 20.0,
                                              "reach": {"linear_error_m": {"mean": 0.1}}}},
               "metrics/pretrain/summary.json": {"data": summary}, "metrics/finetune/summary.json": {"data": summary}}
    [run] = runs_from_exp_show([{"rev": "a" * 40, "data": {"metrics": metrics, "params": {}}, "experiments": None}])
    assert run.wall_time_s == pytest.approx(2020.0)


def test_a_damaged_episodes_file_is_one_line_and_no_output_is_written(tmp_path, capsys):
    """Review: a row cut short raised a bare TypeError, after the figures were drawn (a half-written output)."""
    dirs = write_six_runs(tmp_path / "runs")
    (dirs[0] / "metrics" / "eval_episodes.csv").write_text(EPISODES.replace("agent,train,2,b,0.30,0.01", "agent,train,2,b"))
    path = tmp_path / "targets.yaml"
    path.write_text(TARGETS_YAML)
    out = tmp_path / "aggregate"
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(out), "--targets", str(path)]) == 2
    err = capsys.readouterr().err
    assert "eval_episodes.csv line 4 has fewer cells than its header" in err and err.count("\n") == 1
    assert not out.exists()


def test_episodes_within_are_shown_where_every_run_has_its_episodes(tmp_path):
    dirs = write_six_runs(tmp_path / "runs")
    for d in dirs:
        (d / "metrics" / "eval_episodes.csv").write_text(EPISODES)
    path = tmp_path / "targets.yaml"
    path.write_text("- {reward_form: eq9, reward: dq, seeds: 3, measures: {angle_error_rad: {at_most: 0.1}}}\n")
    [result] = check_targets(read_targets(path), group_runs([load_run(d) for d in dirs]))
    assert "| 2/4, 2/4, 2/4 |" in "\n".join(targets_markdown([result]))  # 0.05 and 0.01 rad <= 0.1


def test_the_aggregate_cli_writes_the_targets_into_the_report_and_its_json(tmp_path):
    dirs = write_six_runs(tmp_path / "runs")
    path = tmp_path / "targets.yaml"
    path.write_text(TARGETS_YAML)
    out = tmp_path / "aggregate"
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(out), "--targets", str(path)]) == 0
    text = (out / "report.md").read_text()
    assert text.index("## Verdict") < text.index("## Targets") < text.index("## Configuration: eq9")
    checked = json.loads((out / "aggregate.json").read_text())["targets"]
    assert len(checked) == 6 and checked[0]["measure"] == "linear_error_m" and checked[0]["met"] is True
    # Without --targets the report has no such section.
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(tmp_path / "plain")]) == 0
    assert "## Targets" not in (tmp_path / "plain" / "report.md").read_text()


@pytest.mark.parametrize("content, message", [
    ("{reward_form: eq9}\n", "holds no list of targets"),
    ("[]\n", "holds no list of targets"),
    ("- 3\n", "entry 1 is a int, not a mapping"),
    ("- {reward_form: eq9, reward: dq, measures: {linear_error_m: {at_most: 0.1}}, seed: 3}\n", "unknown keys ['seed']"),
    ("- {reward_form: eq10, reward: dq, measures: {linear_error_m: {at_most: 0.1}}}\n", "reward_form 'eq10' is not one of"),
    ("- {reward_form: eq9, reward: dqq, measures: {linear_error_m: {at_most: 0.1}}}\n", "reward 'dqq' is not one of"),
    ("- {reward_form: eq9, reward: dq, seeds: 0, measures: {linear_error_m: {at_most: 0.1}}}\n", "seeds 0 is not a whole"),
    ("- {reward_form: eq9, reward: dq, split: test, measures: {linear_error_m: {at_most: 0.1}}}\n", "split 'test'"),
    ("- {reward_form: eq9, reward: dq}\n", "has no measures"),
    ("- {reward_form: eq9, reward: dq, measures: {linear_error: {at_most: 0.1}}}\n", "measure 'linear_error' is not one of"),
    ("- {reward_form: eq9, reward: dq, measures: {linear_error_m: {below: 0.1}}}\n", "is not one bound"),
    ("- {reward_form: eq9, reward: dq, measures: {linear_error_m: {at_most: small}}}\n", "is not one bound"),
    ("- {reward_form: eq9, reward: dq, measures: {linear_error_m: 0.1}}\n", "is not one bound"),
    ("- {reward_form: eq9, reward: dq, split: train, measures: {wall_time_s: {at_most: 1}}}\n", "of no split"),
    ("- [unclosed\n", "is not valid YAML"),
])
def test_a_bad_targets_file_is_one_line_that_names_the_fix_before_any_run_is_read(tmp_path, capsys, content, message):
    path = tmp_path / "targets.yaml"
    path.write_text(content)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        read_targets(path)
    out = tmp_path / "aggregate"
    # No run folder exists: the file is refused first, and nothing is written.
    assert main(["aggregate", "--runs", str(tmp_path / "no-run"), "--out", str(out), "--targets", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and str(path) in err
    assert not out.exists()


def test_a_missing_targets_file_names_the_option(tmp_path, capsys):
    assert main(["aggregate", "--runs", str(tmp_path), "--out", str(tmp_path / "out"),
                 "--targets", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml not found: pass an existing YAML file to --targets, or leave it out" in capsys.readouterr().err


def test_the_paper_budget_targets_file_is_valid_and_holds_the_issue_s_four_targets():
    from pathlib import Path
    targets = read_targets(Path(__file__).resolve().parents[1] / "results" / "paper-budget" / "targets.yaml")
    assert {(t.measure, t.bound, t.value) for t in targets} == {
        ("linear_error_m", "at_most", 0.02), ("angle_error_rad", "at_most", 0.10),
        ("grasp_success_rate", "at_least", 0.90), ("wall_time_s", "at_most", 3600.0)}
    assert {(t.reward_form, t.reward, t.seeds) for t in targets} == {("progress", "dq", 3)}
