"""The report stage: figures and report.md from small but realistic metrics files written here."""

import dataclasses
import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from dqpipe.errors import AssetError
from dqpipe.report.figures import error_bar_lengths, interval_error_bar
from dqpipe.report.statistics import wilson_entry
from dqpipe.report import (
    FIGURES, PAPER_TABLE_III, aggregate_table_iii, fmt_interval, band_over_seeds, build_report, git_revision,
    load_run, lock_hashes, main, per_object_rows, read_training_curve, rolling_mean, runs_from_exp_show, seed_interval,
    wilson_interval,
)

ROOT = Path(__file__).resolve().parents[1]
TRAIN_OBJECTS = ("005_tomato_soup_can", "061_foam_brick")
HELD_OUT = ("077_rubiks_cube",)
EPISODE_COLUMNS = "step,episode,return,length,object_id,table_contacts,knock_overs,ik_failures,linear_error_m,angle_error_rad"
VALIDATION_COLUMNS = ("step,mean_return,linear_error_m,angle_error_rad,euler_error_rad,"
                      "success_10mm,success_20mm,success_50mm,success_pose")
PARAMS = {"seed": 1, "reward": "dq", "objects": {"pretrain": TRAIN_OBJECTS[1], "train": list(TRAIN_OBJECTS),
                                                 "held_out": list(HELD_OUT)},
          "env": {"max_steps": 10}, "evaluate": {"episodes": 4, "episode_seed": 20240501},
          "sac": {"gamma": 0.99, "encoder": "critic"}, "finetune": {"keep_replay_buffer": False}}


def interval(mean, half, n, std=0.1):
    return {"mean": mean, "std": std, "ci95_low": mean - half, "ci95_high": mean + half, "n": n}


def section(linear, angle, grasp, objects, episodes_per_object=2):
    """One eval.json section (agent or oracle) in the evaluate stage's layout."""
    n = episodes_per_object * len(objects)

    def reach(lin, ang, k):
        return {"linear_error_m": interval(lin, 0.02, k), "angle_error_rad": interval(ang, 0.1, k),
                "euler_error_rad": interval(ang * 1.1, 0.1, k), "return": interval(-10.0, 2.0, k),
                "success_10mm": 0.0, "success_20mm": 0.25, "success_50mm": 0.5, "success_pose": 0.25}

    return {
        "episodes": n, "reach": reach(linear, angle, n), "grasp": {"success_rate": grasp},
        "per_object": {o: {"episodes": episodes_per_object, "reach": reach(linear + 0.01 * i, angle, episodes_per_object),
                           "grasp": {"success_rate": min(1.0, grasp + 0.5 * i)}} for i, o in enumerate(objects)},
    }


def write_run(root: Path, *, reward="dq", seed=1, linear=0.2468, angle=0.5791, grasp=0.25, held_out=True,
              pretrain_steps=200, finetune_steps=100, return_offset=0.0, baselines=True) -> Path:
    """A metrics/ tree and params.yaml as the training and evaluate stages write them."""
    metrics = root / "metrics"
    for stage in ("pretrain", "finetune"):
        (metrics / stage).mkdir(parents=True, exist_ok=True)
    ev = {"episodes": 4, "episode_seed": 20240501, "reward": reward, "seed": seed, "model": "models/finetune/best_model.zip",
          **section(linear, angle, grasp, TRAIN_OBJECTS), "wall_seconds": 12.5}
    ev["oracle"] = section(0.0123, 0.0045, 0.75, TRAIN_OBJECTS)
    if baselines:  # the evaluate stage's do-nothing and blind policies and the camera check
        ev["baselines"] = {"do_nothing": section(0.3041, 0.8213, 0.0, TRAIN_OBJECTS),
                           "blind": section(0.0921, 0.8432, 0.0, TRAIN_OBJECTS)}
        ev["ablation"] = {"shuffled_images": section(0.1357, 0.7, 0.0, TRAIN_OBJECTS)}
        for part in (*ev["baselines"].values(), *ev["ablation"].values()):
            part.pop("per_object")
    if held_out:
        ev["held_out"] = section(linear + 0.1, angle + 0.2, 0.0, HELD_OUT, episodes_per_object=4)
        ev["held_out"]["oracle"] = section(0.04, 0.11, 0.5, HELD_OUT, episodes_per_object=4)
    # The evaluate stage's layout: only the top level counts its episodes; headline numbers in eval.json,
    # per-object ones beside it.
    for part in (ev["oracle"], *(ev.get("baselines") or {}).values(), *(ev.get("ablation") or {}).values(),
                 *([ev["held_out"], ev["held_out"]["oracle"]] if held_out else [])):
        part.pop("episodes")
    per_object = {}
    for split, part in (("train", ev), ("held_out", ev.get("held_out"))):
        if part is not None:
            per_object[split] = {"agent": part.pop("per_object"), "oracle": part["oracle"].pop("per_object")}
    (metrics / "eval.json").write_text(json.dumps(ev, indent=2))
    (metrics / "eval_per_object.json").write_text(json.dumps(per_object, indent=2))
    for stage, steps in (("pretrain", pretrain_steps), ("finetune", finetune_steps)):
        rows = [EPISODE_COLUMNS]
        for e, step in enumerate(range(10, steps + 1, 10), start=1):
            rows.append(f"{step},{e},{-20.0 + 0.05 * step + return_offset},10,{TRAIN_OBJECTS[e % 2]},0,0,0,0.3,0.5")
        (metrics / stage / "episodes.csv").write_text("\n".join(rows) + "\n")
        val = [VALIDATION_COLUMNS] + [f"{s},{-5.0 + s / 100},{0.3 - s / 2000},{0.6 - s / 1000},0.6,0,0,0,0"
                                      for s in range(100, steps + 1, 100)]
        (metrics / stage / "validation.csv").write_text("\n".join(val) + "\n")
        best = {"step": steps, "mean_return": -5.0 + steps / 100, "linear_error_m": 0.3 - steps / 2000,
                "angle_error_rad": 0.6 - steps / 1000, "euler_error_rad": 0.6, "success_10mm": 0.0,
                "success_20mm": 0.0, "success_50mm": 0.0, "success_pose": 0.0}
        (metrics / stage / "summary.json").write_text(json.dumps({"best": best, "steps": steps + 1, "stage": stage,
                                                                  "wall_seconds": 100.0, "wall_seconds_this_session": 40.0}))
    (root / "params.yaml").write_text(yaml.safe_dump({**PARAMS, "reward": reward, "seed": seed}))
    return root


def assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        assert image.format == "PNG" and min(image.size) > 100


def test_report_has_valid_figures_and_the_numbers_of_the_files(tmp_path):
    run = write_run(tmp_path / "run")
    _set_compute(run, precision="bf16", processor="CPU A")
    report = build_report(run / "metrics", tmp_path / "reports", PARAMS, repo_root=tmp_path)
    text = report.read_text()

    for name in FIGURES.values():
        assert_png(tmp_path / "reports" / "figures" / name)
        assert f"](figures/{name})" in text
    # The paper's Table III beside ours, in one markdown row per error.
    linear_row = next(line for line in text.splitlines() if line.startswith("| linear error (m) | 0.11 |"))
    assert "| 0.71 |" in linear_row and "0.247 ± 0.020 (n=4)" in linear_row and "0.012 ± 0.020 (n=4)" in linear_row
    angle_row = next(line for line in text.splitlines() if line.startswith("| angle error (rad) | 0.80 | 1.45 |"))
    assert "0.579 ± 0.100 (n=4)" in angle_row
    # ... and beside the baselines and the camera check, on the same episodes.
    header = next(line for line in text.splitlines() if line.startswith("| final error | paper DQ |"))
    assert "do nothing" in header and "blind (one fixed pose)" in header and "shuffled images" in header
    assert "0.304 ± 0.020 (n=4)" in linear_row and "0.092 ± 0.020 (n=4)" in linear_row and "0.136 ± 0.020" in linear_row
    assert PAPER_TABLE_III["euler"]["angle_error_rad"] == 1.45
    # Grasp per object and overall, the held-out section and the paper's grasp numbers with their source.
    assert "| `061_foam_brick` | 2 | 0.75 | 1.00 |" in text
    assert "| **overall** | 4 | 0.25 | 0.75 |" in text
    assert "| `077_rubiks_cube` | 4 | 0.00 | 0.50 |" in text and "0.347 ± 0.020 (n=4)" in text
    # The held-out section holds no episode count of its own: its overall row counts its reach rows (was blank).
    assert f"| **overall** | {4 * len(HELD_OUT)} | 0.00 | 0.50 |" in text
    assert "0.70 ± 0.20" in text and "plotting script" in text
    # Validation: best checkpoint of each stage from summary.json.
    assert "| pretrain | 201 | 200 | -3.00 | 0.200 | 0.400 | 0.00 |" in text
    # Params as YAML, and provenance without a git checkout or lock.
    params_block = re.search(r"```yaml\n(.*?)```", text, re.S).group(1)
    assert yaml.safe_load(params_block)["objects"]["held_out"] == list(HELD_OUT)
    assert "not a git checkout" in text and "dvc.lock: no entry" in text
    assert "- pretrain computed on: cpu bf16, CPU A, 1 torch thread" in text and "- finetune computed on: cpu bf16" in text


def test_report_quotes_the_lock_hash_and_whether_eval_json_still_matches_it(tmp_path):
    run = write_run(tmp_path / "run")
    eval_md5 = hashlib.md5((run / "metrics" / "eval.json").read_bytes()).hexdigest()
    lock = {"schema": "2.0", "stages": {"evaluate": {
        "cmd": "python stages/evaluate.py",
        "deps": [{"path": "models/finetune", "hash": "md5", "md5": "0123456789abcdef0123456789abcdef.dir"}],
        "outs": [{"path": "metrics/eval.json", "hash": "md5", "md5": eval_md5}]}}}
    (run / "dvc.lock").write_text(yaml.safe_dump(lock))
    hashes = lock_hashes(run / "dvc.lock", run / "metrics" / "eval.json")
    assert [(h["path"], h["matches"]) for h in hashes] == [("models/finetune", None), ("metrics/eval.json", True)]
    text = build_report(run / "metrics", tmp_path / "reports", PARAMS, repo_root=run).read_text()
    assert "`models/finetune`: md5 `0123456789abcdef0123456789abcdef.dir`" in text
    assert f"md5 `{eval_md5}` (matches the file)" in text


@pytest.mark.parametrize("missing, stage", [
    ("eval.json", "evaluate"), ("finetune/episodes.csv", "finetune"),
    ("pretrain/validation.csv", "pretrain"), ("finetune/summary.json", "finetune"),
])
def test_a_missing_metrics_file_names_the_stage_and_keeps_the_old_report(tmp_path, missing, stage):
    run = write_run(tmp_path / "run")
    out = tmp_path / "reports"
    build_report(run / "metrics", out, PARAMS, repo_root=tmp_path)
    before = (out / "report.md").read_text()
    (run / "metrics" / missing).unlink()
    with pytest.raises(AssetError) as info:
        build_report(run / "metrics", out, PARAMS, repo_root=tmp_path)
    message = str(info.value)
    assert "\n" not in message and missing in message and f"dvc repro {stage}" in message
    assert (out / "report.md").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reports", "run"]  # no temp folder left behind


def test_rolling_mean_is_trailing_with_a_short_start():
    assert np.allclose(rolling_mean([1, 2, 3, 4, 5], 2), [1, 1.5, 2.5, 3.5, 4.5])
    assert np.allclose(rolling_mean([4, 0, 2], 10), [4, 2, 2])


def test_training_curve_steps(tmp_path):
    run = write_run(tmp_path / "run", pretrain_steps=200, finetune_steps=100)
    curve = read_training_curve(run / "metrics")
    # Pre-training's summary says 201 steps: fine-tuning's step 10 lands at 211.
    assert curve.finetune_start_step == 201
    assert curve.steps[19] == 200 and curve.steps[20] == 211 and curve.steps[-1] == 301
    assert len(curve.returns) == 30 and (curve.stage == "finetune").sum() == 10


def test_intervals_by_hand():
    s = seed_interval([0.1, 0.2, 0.3])
    # t(0.975, 2) = 4.302653; std = 0.1; half = 4.302653 * 0.1 / sqrt(3) = 0.248414
    assert s["mean"] == pytest.approx(0.2) and s["std"] == pytest.approx(0.1) and s["n"] == 3
    assert s["ci95_high"] - s["mean"] == pytest.approx(0.248414, abs=1e-6)
    low, high = wilson_interval(0.5, 4)  # centre 0.5, half 1.96·sqrt(0.0625 + 0.0600)/1.9604 = 0.34996
    assert (low, high) == (pytest.approx(0.150039, abs=1e-5), pytest.approx(0.849961, abs=1e-5))
    band = band_over_seeds([(np.array([0.0, 10.0]), np.array([1.0, 1.0])), (np.array([0.0, 12.0]), np.array([3.0, 3.0]))],
                           points=5)
    assert band["step"][-1] == 10.0  # the common range only
    assert np.allclose(band["mean"], 2) and np.allclose(band["min"], 1) and np.allclose(band["max"], 3)


def test_a_drawn_interval_never_reaches_past_the_values_its_metric_can_take():
    # Three seeds' angles 0.5 / 1.5 / 3.1 rad: the t-interval's top is 4.29 rad, past the largest rotation (π).
    s = seed_interval([0.5, 1.5, 3.1])
    assert s["ci95_high"] > np.pi and s["ci95_low"] < 0
    below, above = error_bar_lengths(s["mean"], s["ci95_low"], s["ci95_high"], "angle_error_rad")
    assert (s["mean"] - below, s["mean"] + above) == (pytest.approx(0.0), pytest.approx(np.pi))
    below, above = error_bar_lengths(0.05, -0.10, 0.20, "success_rate")
    assert (below, above) == (pytest.approx(0.05), pytest.approx(0.15))
    assert error_bar_lengths(0.3, 0.1, 9.0, "linear_error_m") == (pytest.approx(0.2), pytest.approx(8.7))
    # One seed has no interval: no bar, as the table's "no interval" (not a zero-length one).
    assert interval_error_bar(seed_interval([0.4]), "angle_error_rad") is None
    assert interval_error_bar(s, "angle_error_rad") == [[pytest.approx(s["mean"])], [pytest.approx(np.pi - s["mean"])]]


@given(st.sampled_from(["linear_error_m", "angle_error_rad", "success_rate"]),
       st.floats(0, 1), st.floats(0, 5), st.floats(0, 5))
def test_a_drawn_interval_stays_inside_its_interval_and_its_metric_range(metric, mean, below_mean, above_mean):
    low, high = mean - below_mean, mean + above_mean
    below, above = error_bar_lengths(mean, low, high, metric)
    floor, ceiling = {"linear_error_m": (0, np.inf), "angle_error_rad": (0, np.pi), "success_rate": (0, 1)}[metric]
    assert 0 <= below <= below_mean + 1e-12 and 0 <= above <= above_mean + 1e-12
    assert floor - 1e-12 <= mean - below and mean + above <= ceiling + 1e-12


LINEAR = {"dq": (0.10, 0.20, 0.30), "euler": (0.60, 0.70, 0.95)}
ANGLE = {"dq": (0.5, 0.7, 0.9), "euler": (1.2, 1.5, 1.5)}
GRASP = {"dq": (0.5, 0.75, 1.0), "euler": (0.0, 0.25, 0.0)}


def write_six_runs(root: Path) -> list[Path]:
    dirs = []
    for reward in ("dq", "euler"):
        for i, seed in enumerate((1, 2, 3)):
            dirs.append(write_run(root / f"{reward}-{seed}", reward=reward, seed=seed, linear=LINEAR[reward][i],
                                  angle=ANGLE[reward][i], grasp=GRASP[reward][i], return_offset=seed + (5 if reward == "dq" else 0)))
    return dirs


def test_aggregate_over_two_rewards_and_three_seeds(tmp_path):
    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    table = aggregate_table_iii(runs)
    dq, euler = table["dq"]["agent"], table["euler"]["agent"]
    assert table["dq"]["runs"] == 3 and table["dq"]["seeds"] == [1, 2, 3]
    # By hand: dq linear 0.1/0.2/0.3 -> mean 0.2, std 0.1, half 4.302653·0.1/√3 = 0.248414
    assert dq["linear_error_m"]["mean"] == pytest.approx(0.2)
    assert dq["linear_error_m"]["ci95_high"] == pytest.approx(0.2 + 0.248414, abs=1e-6)
    # euler linear 0.6/0.7/0.95 -> mean 0.75, std sqrt(((-.15)²+(-.05)²+.2²)/2) = 0.180278, half 0.447832
    assert euler["linear_error_m"]["mean"] == pytest.approx(0.75)
    assert euler["linear_error_m"]["std"] == pytest.approx(0.180278, abs=1e-6)
    assert euler["linear_error_m"]["ci95_high"] - 0.75 == pytest.approx(0.447832, abs=1e-5)
    # euler angle 1.2/1.5/1.5 -> mean 1.4; grasp dq 0.5/0.75/1 -> mean 0.75, std 0.25, half 0.621033
    assert euler["angle_error_rad"]["mean"] == pytest.approx(1.4)
    assert dq["grasp_success_rate"]["mean"] == pytest.approx(0.75)
    assert dq["grasp_success_rate"]["ci95_low"] == pytest.approx(0.75 - 0.621033, abs=1e-5)
    assert dq["grasp_success_rate"]["ci95_high"] == 1.0 and dq["grasp_success_rate"]["clipped"]  # 1.371: clipped
    # The baselines and the camera check aggregate over the same runs.
    assert table["dq"]["blind"]["linear_error_m"]["mean"] == pytest.approx(0.0921)
    assert table["euler"]["shuffled_images"]["linear_error_m"]["mean"] == pytest.approx(0.1357)
    # The baselines and the oracle are the same in every run (they do not learn, on the same episodes): no spread
    # over runs, so their interval is one run's over its 4 episodes. Regression: it was a zero-width interval
    # over the 3 runs ("0.304 ± 0.000 (n=3)"), one measurement counted three times.
    assert table["dq"]["do_nothing"]["linear_error_m"] == {**interval(0.3041, 0.02, 4), "over": "episodes", "runs": 3}
    oracle = table["dq"]["oracle"]
    assert oracle["linear_error_m"]["ci95_high"] == pytest.approx(0.0123 + 0.02) and oracle["linear_error_m"]["n"] == 4
    low, high = wilson_interval(0.75, 4)
    assert oracle["grasp_success_rate"] == {"mean": 0.75, "ci95_low": low, "ci95_high": high, "n": 4,
                                            "interval": "wilson", "over": "episodes", "runs": 3}
    assert fmt_interval(table["dq"]["do_nothing"]["linear_error_m"]) == "0.304 ± 0.020 (4 episodes; the same in all 3 runs)"
    assert fmt_interval(oracle["grasp_success_rate"], 2) == f"0.75 [{low:.2f}, {high:.2f}] (4 episodes; the same in all 3 runs)"
    held = aggregate_table_iii(runs, "held_out")
    assert held["dq"]["agent"]["linear_error_m"]["mean"] == pytest.approx(0.3)


def test_an_interval_over_seeds_is_clipped_to_the_values_its_measure_can_take(tmp_path):
    """Regression: the paper-budget grid's Euler grasp success 0.00 / 0.00 / 0.14 over three seeds printed
    "0.05 ± 0.15 (n=3)", an interval down to -0.10, which no rate can be; the figures already clipped it. By hand:
    euler grasp 0/0.25/0 -> mean 0.0833, std 0.144338, half 4.302653·0.144338/√3 = 0.358554, low -0.275 -> 0."""
    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    table = aggregate_table_iii(runs)
    grasp = table["euler"]["agent"]["grasp_success_rate"]
    assert grasp["ci95_low"] == 0.0 and grasp["ci95_high"] == pytest.approx(0.083333 + 0.358554, abs=1e-5)
    assert grasp["clipped"] and grasp["std"] == pytest.approx(0.144338, abs=1e-6)  # the raw interval stays recomputable
    assert fmt_interval(grasp, 2) == "0.08 [0.00, 0.44] (n=3)"
    # Inside its range an interval keeps its ± form and no mark.
    linear = table["euler"]["agent"]["linear_error_m"]
    assert "clipped" not in linear and fmt_interval(linear) == "0.750 ± 0.448 (n=3)"
    assert fmt_interval(table["dq"]["agent"]["linear_error_m"]) == "0.200 [0.000, 0.448] (n=3)"  # 0.2 ± 0.248
    # An angle past π (the largest rotation) and a linear error below 0 are clipped the same way.
    from dqpipe.report.statistics import clipped_to_range
    angle = clipped_to_range(seed_interval([0.5, 1.5, 3.1]), "angle_error_rad")
    assert (angle["ci95_low"], angle["ci95_high"]) == (0.0, pytest.approx(np.pi)) and angle["clipped"]
    assert fmt_interval(angle) == "1.700 [0.000, 3.142] (n=3)"
    # An interval over one run's episodes (a Wilson interval, the baselines') is already inside: left as it is.
    oracle = table["dq"]["oracle"]["grasp_success_rate"]
    assert oracle["interval"] == "wilson" and "clipped" not in oracle


def test_a_baseline_of_one_run_keeps_its_interval_over_episodes_and_the_agent_has_none(tmp_path):
    """With one run on a side (the learning form's first seed), the baselines and the oracle still stand on their
    episodes: their interval is over them, as with three runs. Regression: "0.304 (n=1, no interval)" beside
    "0.304 ± 0.020" for the same baseline on the same episodes in the three-seed configuration. The agent's one
    run has no spread over seeds, and says so."""
    [run] = [load_run(d) for d in write_six_runs(tmp_path / "runs") if d.name == "dq-1"]
    row = aggregate_table_iii([run])["dq"]
    assert row["do_nothing"]["linear_error_m"] == {**interval(0.3041, 0.02, 4), "over": "episodes", "runs": 1}
    assert fmt_interval(row["do_nothing"]["linear_error_m"]) == "0.304 ± 0.020 (4 episodes; one run)"
    low, high = wilson_interval(0.75, 4)
    assert row["oracle"]["grasp_success_rate"]["ci95_low"] == low and row["oracle"]["grasp_success_rate"]["runs"] == 1
    assert fmt_interval(row["agent"]["linear_error_m"]) == "0.100 (n=1, no interval)"
    assert "over" not in row["shuffled_images"]["linear_error_m"]


def test_the_verdict_sets_each_agent_against_the_blind_baseline_on_the_same_episodes(tmp_path):
    """A DQ-vs-Euler verdict alone let both agents look good where neither beats one fixed pose (the paper-budget
    eq9 agents: 0.114 and 0.150 m against blind's 0.085). By hand: DQ linear 0.2 ± 0.248 against blind's 0.0921
    (within), angle 0.7 ± 0.497 against 0.8432, grasp 0.75 ± 0.621 against 0.0 (outside); Euler linear 0.75 ± 0.448
    (outside), angle 1.4 ± 0.430 (outside), grasp 0.083 ± 0.359 (within)."""
    from dqpipe.report.aggregate import against_baseline_markdown

    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    text = against_baseline_markdown("eq9", aggregate_table_iii(runs))
    assert text.startswith("**eq9, against the blind (one fixed pose) baseline** (the same episodes; means over runs): ")
    assert ("DQ: linear error 0.200 against 0.092 m (blind better; within DQ's 95 % interval over seeds), "
            "angle error 0.700 against 0.843 rad (DQ better; within DQ's 95 % interval over seeds), "
            "grasp success 0.75 against 0.00 (DQ better; outside DQ's 95 % interval over seeds); ") in text
    assert ("Euler: linear error 0.750 against 0.092 m (blind better; outside Euler's 95 % interval over seeds), "
            "angle error 1.400 against 0.843 rad (blind better; outside Euler's 95 % interval over seeds), "
            "grasp success 0.08 against 0.00 (Euler better; within Euler's 95 % interval over seeds).") in text
    assert text.endswith("Not better than it in the mean: DQ on linear error; Euler on linear error, angle error.")
    one = against_baseline_markdown("progress", aggregate_table_iii([r for r in runs if r.seed == 1]))
    assert "DQ: linear error 0.100 against 0.092 m (blind better; one run)" in one
    assert against_baseline_markdown("eq9", {}) == ""
    # Every seed alike (no grasp in any run): the agent's interval is over one run's episodes, and says so.
    alike = aggregate_table_iii(runs)
    alike["euler"]["agent"]["grasp_success_rate"] = {**wilson_entry(0.0, 4), "over": "episodes", "runs": 3}
    assert ("grasp success 0.00 against 0.00 (neither better; within Euler's 95 % interval over its episodes "
            "(every run alike))") in against_baseline_markdown("eq9", alike)


def test_aggregate_cli_writes_report_json_and_figures(tmp_path, capsys):
    dirs = write_six_runs(tmp_path / "runs")
    out = tmp_path / "aggregate"
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(out), "--window", "5", "--band", "std"]) == 0
    [group] = json.loads((out / "aggregate.json").read_text())["configurations"]
    assert group["train"]["euler"]["agent"]["linear_error_m"]["mean"] == pytest.approx(0.75)
    assert len(group["runs"]) == 6 and group["label"] == "eq9"
    text = (out / "report.md").read_text()
    assert "| linear error (m) | DQ | 0.11 | 0.200 [0.000, 0.448] (n=3) |" in text  # 0.2 ± 0.248, clipped at 0
    assert "| linear error (m) | Euler | 0.71 | 0.750 ± 0.448 (n=3) |" in text
    assert "| 0.304 ± 0.020 (4 episodes; the same in all 3 runs) |" in text and "± 0.000" not in text
    verdicts = text.split("## Configuration")[0]
    assert "**eq9, against the blind (one fixed pose) baseline**" in verdicts
    # The held-out objects get a verdict of their own (held-out linear error = the trained objects' + 0.1 m).
    assert "**eq9, held-out objects** (3 DQ and 3 Euler runs, means over runs, DQ first): linear error 0.300 against 0.850 m" in verdicts
    assert set(group["figures"]) == {"table_iii", "grasp_success", "training_reward"}
    for name in group["figures"].values():
        assert_png(out / "figures" / name)
    # The report's folder may hold the runs and the videos too (results/paper-budget/): a rebuild leaves them
    # alone, replaces its own figures whole and links the videos.
    (out / "figures" / "stale.png").write_bytes(b"")
    (out / "table.csv").write_text("kept\n")
    videos = out / "videos" / "eq9"
    videos.mkdir(parents=True)
    from PIL import Image
    Image.new("RGB", (8, 8)).save(videos / "episode0_x_dq_vs_euler.gif")
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(out), "--videos", str(out / "videos")]) == 0
    assert (out / "table.csv").read_text() == "kept\n" and not (out / "figures" / "stale.png").exists()
    text = (out / "report.md").read_text()
    assert "## Evaluation videos" in text and "![videos/eq9/episode0_x_dq_vs_euler.gif](videos/eq9/episode0_x_dq_vs_euler.gif)" in text
    assert json.loads((out / "aggregate.json").read_text())["videos"] == ["videos/eq9/episode0_x_dq_vs_euler.gif"]
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(out), "--videos", str(tmp_path / "none")]) == 2
    assert "videos folder" in capsys.readouterr().err
    # A run folder without metrics: one line naming the stage, exit status 2.
    (tmp_path / "empty").mkdir()
    assert main(["aggregate", "--runs", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "dvc repro evaluate" in capsys.readouterr().err


def _add_equivalent_angle(run_dir: Path, value: float) -> None:
    """Give every section of a run's eval.json the angle to the nearest equivalent grasp (evaluations since
    2026-12-18 measure it)."""
    path = run_dir / "metrics" / "eval.json"
    ev = json.loads(path.read_text())
    parts = [ev, ev["oracle"], *ev["baselines"].values(), *ev["ablation"].values(), ev["held_out"], ev["held_out"]["oracle"]]
    for part in parts:
        part["reach"]["angle_error_equivalent_rad"] = interval(value, 0.05, 4)
    path.write_text(json.dumps(ev))


def test_the_equivalent_angle_is_reported_where_every_run_measured_it(tmp_path):
    dirs = write_six_runs(tmp_path / "runs")
    out = tmp_path / "aggregate"
    row = "| angle error, nearest equivalent grasp (rad) | DQ | — | 0.400 ± 0.050 (4 episodes; the same in all 3 runs) |"
    for d in dirs[1:]:
        _add_equivalent_angle(d, 0.4)
    # One run (dq seed 1) evaluated before it was measured: no row (never a mean over some of the seeds).
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(out)]) == 0
    assert "nearest equivalent grasp" not in (out / "report.md").read_text()
    _add_equivalent_angle(dirs[0], 0.4)
    assert main(["aggregate", "--runs", *map(str, dirs), "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert row in text and "| angle error, nearest equivalent grasp (rad) | Euler | — |" in text
    # The paper's angle rows are unchanged beside it.
    assert "| angle error (rad) | DQ | 0.80 | 0.700 ± 0.497 (n=3) |" in text


def exp_entry(rev, name, reward, seed, linear, error=None):
    metrics = {"metrics/eval.json": {"data": {"reward": reward, "seed": seed, "episodes": 4,
                                              "reach": {"linear_error_m": interval(linear, 0.01, 4),
                                                        "angle_error_rad": interval(0.5, 0.1, 4)},
                                              "grasp": {"success_rate": 0.5}}}}
    return {"rev": rev, "name": name, "error": error,
            "data": {"rev": rev, "timestamp": "2026-01-01T00:00:00", "meta": {}, "deps": {}, "outs": {},
                     "params": {"params.yaml": {"data": {"seed": seed, "reward": reward}}}, "metrics": metrics}}


def test_runs_from_dvc_exp_show_json():
    """DVC 3.x layout: revisions with ``experiments`` ranges of ``revs`` (checked against `dvc exp show --json`)."""
    baseline = exp_entry("a" * 40, "main", "dq", 1, 0.2)
    workspace = {**exp_entry("workspace", None, "dq", 1, 0.2), "experiments": None}  # same file as the baseline
    queued = {"rev": "c" * 40, "name": "exp-queued", "data": {"rev": "c" * 40, "metrics": {}, "params": {}}}
    failed = {"rev": "d" * 40, "name": "exp-failed", "error": {"type": "ReproductionError", "msg": "failed"}}
    # As DVC 3.67 writes a metrics file it could not read at that revision:
    unreadable = {**exp_entry("e" * 40, "exp-lost", "dq", 3, 0.3), "experiments": None}
    unreadable["data"]["metrics"] = {"metrics/eval.json": {"error": {"type": "FileNotFoundError", "msg": "No such file"}}}
    baseline["experiments"] = [
        {"name": "exp-euler-2", "executor": None, "revs": [exp_entry("b" * 40, None, "euler", 2, 0.7)]},
        {"name": "exp-queued", "executor": {"state": "queued", "name": "dvc-task", "local": None}, "revs": [queued]},
        {"name": "exp-failed", "executor": None, "revs": [failed]},
        {"name": "exp-lost", "executor": None, "revs": [unreadable]},
    ]
    runs = runs_from_exp_show([workspace, baseline])
    # The unnamed experiment takes its range's name; an unnamed commit its short sha.
    assert [(r.name, r.reward, r.seed, r.curve) for r in runs] == [("main", "dq", 1, None), ("exp-euler-2", "euler", 2, None)]
    assert [r.revision for r in runs] == ["a" * 40] * 2  # an experiment ran its baseline commit's code
    table = aggregate_table_iii(runs)
    assert table["euler"]["agent"]["linear_error_m"]["mean"] == pytest.approx(0.7)
    assert fmt_interval(table["euler"]["agent"]["linear_error_m"]) == "0.700 (n=1, no interval)"


def test_git_revision_of_the_checkout():
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    revision = git_revision(ROOT)
    assert re.fullmatch(r"[0-9a-f]{40}", revision["commit"]) and isinstance(revision["dirty"], bool)
    assert git_revision(Path("/")) == {"commit": None, "dirty": None}  # not a checkout: said, not guessed


@pytest.mark.parametrize("grasp", [0.0, 1.0])
def test_report_of_an_agent_that_never_or_always_grasps(tmp_path, grasp):
    """Regression: a 0 % grasp rate made Wilson's lower bound 1e-17 above the rate, a negative error bar."""
    run = write_run(tmp_path / "run", grasp=grasp)
    report = build_report(run / "metrics", tmp_path / "reports", PARAMS, repo_root=tmp_path)
    assert_png(tmp_path / "reports" / "figures" / FIGURES["grasp_success"])
    assert report.exists()
    for n in (1, 4, 50):
        low, high = wilson_interval(grasp, n)
        assert low <= grasp <= high


def _set_params(run_dir, **changes):
    params = yaml.safe_load((run_dir / "params.yaml").read_text())
    for dotted, value in changes.items():
        *parents, key = dotted.split("__")
        node = params
        for parent in parents:
            node = node.setdefault(parent, {})
        node[key] = value
    (run_dir / "params.yaml").write_text(yaml.safe_dump(params))


def test_aggregate_groups_runs_by_configuration_never_averaging_two(tmp_path):
    """Regression: runs of two reward forms (or any other param) were averaged into one Table III row."""
    from dqpipe.report import build_aggregate, group_runs

    dirs = write_six_runs(tmp_path / "runs")
    for d in dirs[:2]:  # dq seeds 1 and 2 in the progress form
        _set_params(d, reward_form="progress")
    _set_params(dirs[1], sac__gamma=0.95)  # ... and one of them with another discount
    _set_params(dirs[3], assets__ycb_base_url="file:///elsewhere", sac__torch_threads=2,  # where from, how fast:
                evaluate__workers=4)                                                     # the same config
    _set_params(dirs[4], workers=3)  # where the worker count lives now (evaluate.workers above: older runs)
    for d in dirs:  # one commit, but for the last run: other code, never averaged with the rest
        (d / "git-revision").write_text(("b" if d == dirs[5] else "a") * 40 + "\n")
    runs = [load_run(d) for d in dirs]
    groups = group_runs(runs)
    assert [(g.label, [r.name for r in g.runs]) for g in groups] == [
        ("progress (sac.gamma=0.99)", ["dq-1"]), ("progress (sac.gamma=0.95)", ["dq-2"]),
        ("eq9 (code revision=aaaaaaaaaa)", ["dq-3", "euler-1", "euler-2"]), ("eq9 (code revision=bbbbbbbbbb)", ["euler-3"])]
    assert groups[2].differences == {"code revision": "a" * 10, "reward_form": "eq9", "sac.gamma": 0.99}
    report = build_aggregate(runs, tmp_path / "out").read_text()
    data = json.loads((tmp_path / "out" / "aggregate.json").read_text())
    eq9 = data["configurations"][2]
    assert eq9["train"]["dq"]["agent"]["linear_error_m"]["mean"] == pytest.approx(0.3)  # dq-3 alone, not 0.2
    assert eq9["train"]["dq"]["runs"] == 1 and data["configurations"][0]["train"].keys() == {"dq"}
    assert eq9["train"]["euler"]["agent"]["linear_error_m"]["mean"] == pytest.approx(0.65)  # euler-1, -2: not -3
    assert "**progress (sac.gamma=0.99):** no verdict: it needs runs of both rewards." in report
    assert "## Configuration: eq9 (code revision=aaaaaaaaaa)" in report and "The runs come from 2 commits:" in report
    assert "| euler-3 | eq9 (code revision=bbbbbbbbbb) | euler | 3 | 4 | bbbbbbbbbb |" in report
    for g in data["configurations"]:
        for figure in g["figures"].values():
            assert_png(tmp_path / "out" / "figures" / figure)


def _set_compute(run_dir, **record):
    """The compute record the training stages write into their summary.json (dqpipe.learn.compute.describe)."""
    for stage in ("pretrain", "finetune"):
        path = run_dir / "metrics" / stage / "summary.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "compute": {"device": "cpu", "torch_threads": 1, **record}}))


def test_aggregate_never_averages_bf16_and_fp32_runs(tmp_path):
    """Regression: ``sac.precision: auto`` trains in bf16 or fp32 by machine, and seeds run on two machines were
    averaged as one configuration (nothing recorded which)."""
    from dqpipe.report import build_aggregate, group_runs
    from dqpipe.report.aggregate import run_table_row

    dirs = write_six_runs(tmp_path / "runs")
    for d in dirs:
        _set_compute(d, precision="fp32" if d == dirs[2] else "bf16", processor="CPU A")
    _set_params(dirs[0], sac__precision="bf16")  # asked for bf16 and got it: the same as auto resolved to bf16
    runs = [load_run(d) for d in dirs]
    assert runs[2].compute["precision"] == "fp32"
    groups = group_runs(runs)
    assert [(g.label, [r.name for r in g.runs]) for g in groups] == [
        ("eq9 (sac.precision=bf16)", ["dq-1", "dq-2", "euler-1", "euler-2", "euler-3"]), ("eq9 (sac.precision=fp32)", ["dq-3"])]
    report = build_aggregate(runs, tmp_path / "out").read_text()
    assert "| dq-3 | eq9 (sac.precision=fp32) | dq | 3 | 4 | unknown | cpu fp32, CPU A, 1 torch thread |" in report
    assert "not recorded" not in report
    row = run_table_row(dirs[2])
    assert (row["precision"], row["processor"]) == ("fp32", "CPU A")
    # Runs of code that predates the record: said so, in the report and in the table.
    older = load_run(write_six_runs(tmp_path / "older")[0])
    assert older.compute is None
    assert "\"not recorded\"" in build_aggregate([older], tmp_path / "out2").read_text()
    assert run_table_row(tmp_path / "older" / older.name)["precision"] == ""


def test_verdict_is_written_from_the_numbers(tmp_path):
    from dqpipe.report import compare_rewards, verdict_markdown

    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    comparison = compare_rewards(runs)
    # dq linear 0.1/0.2/0.3 against euler 0.6/0.7/0.95: ranges apart; grasp 0.5/0.75/1 against 0/0.25/0.
    assert comparison["linear_error_m"]["difference"] == pytest.approx(-0.55)
    assert comparison["linear_error_m"]["wins"] and comparison["linear_error_m"]["beyond_seed_spread"]
    text = verdict_markdown("eq9", comparison)
    assert "linear error 0.200 against 0.750 m (DQ better by 0.550 m, beyond the spread over seeds" in text
    assert "grasp success 0.75 against 0.08 (DQ better by 0.67, beyond" in text
    assert text.endswith("DQ beats Euler beyond the spread over seeds on linear error, angle error, grasp success "
                         "(every seed of one better than every seed of the other); significant at the 5 % level (Welch) "
                         "on linear error (DQ better), angle error (DQ better), grasp success (DQ better).")
    # Two seeds a side, as the paper grid's eq9 grasp success (DQ 0.22, 0.12; Euler 0.00, 0.04): ranges apart,
    # but Welch p = 0.17. The verdict said "DQ beats Euler beyond the spread over seeds" and nothing else.
    grasps = {"dq-1": 0.22, "dq-2": 0.12, "euler-1": 0.0, "euler-2": 0.04}
    two = [dataclasses.replace(r, eval={**r.eval, "grasp": {**r.eval["grasp"], "success_rate": grasps[r.name]}})
           for r in runs if r.name in grasps]
    grasp = compare_rewards(two)["grasp_success_rate"]
    assert grasp["beyond_seed_spread"] and grasp["welch_p"] == pytest.approx(0.17, abs=0.005)
    text = verdict_markdown("eq9", compare_rewards(two))
    assert "grasp success 0.17 against 0.02 (DQ better by 0.15, beyond the spread over seeds, Welch p = 0.17)" in text
    assert text.endswith("DQ beats Euler beyond the spread over seeds on linear error, angle error, grasp success "
                         "(every seed of one better than every seed of the other); significant at the 5 % level (Welch) "
                         "on linear error (DQ better).")
    # Overlapping seed ranges: better in the mean, but not beyond the spread.
    close = [r if r.name != "dq-3" else dataclasses.replace(r, eval={**r.eval, "reach": {
        **r.eval["reach"], "linear_error_m": {**r.eval["reach"]["linear_error_m"], "mean": 0.65}}}) for r in runs]
    linear = compare_rewards(close)["linear_error_m"]
    assert linear["wins"] and not linear["beyond_seed_spread"]
    assert "within the spread over seeds" in verdict_markdown("eq9", compare_rewards(close))
    # Nothing significant: the paragraph says so, with the runs it rests on.
    swapped = {"dq-1": "euler", "dq-3": "euler", "euler-1": "dq", "euler-3": "dq"}
    mixed = [dataclasses.replace(r, reward=swapped.get(r.name, r.reward)) for r in runs]
    assert verdict_markdown("eq9", compare_rewards(mixed)).endswith(
        "no difference is significant at the 5 % level (Welch, n = 3 and 3).")


def _with_linear(run, value):
    return dataclasses.replace(run, eval={**run.eval, "reach": {
        **run.eval["reach"], "linear_error_m": {**run.eval["reach"]["linear_error_m"], "mean": value}}})


def test_a_run_with_a_nan_figure_gives_no_verdict_on_it(tmp_path):
    """Regression: a NaN mean (a split without episodes) compared False with everything, so the verdict read
    "linear error nan against 0.750 m (Euler better by nan m, beyond the spread over seeds)"."""
    from dqpipe.report import compare_rewards, verdict_markdown

    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    nan_one = [_with_linear(r, math.nan) if r.name == "dq-1" else r for r in runs]
    linear = compare_rewards(nan_one)["linear_error_m"]
    assert linear["dq"] == [0.2, 0.3] and linear["dq_mean"] == pytest.approx(0.25)
    assert linear["beyond_seed_spread"] and math.isfinite(linear["welch_p"])
    nan_all = [_with_linear(r, math.nan) if r.reward == "dq" else r for r in runs]
    assert "linear_error_m" not in compare_rewards(nan_all)
    assert "nan" not in verdict_markdown("eq9", compare_rewards(nan_all))


def test_a_nan_figure_of_one_run_leaves_that_run_out_of_the_table_cell_and_the_verdict_counts_it_per_measure(tmp_path):
    """Regression: one run's NaN (no episodes in a split) blanked the Table III cell ("n/a ± n/a (n=3)") while the
    verdict dropped the run on that measure alone, and its header counted the runs of the first measure only."""
    from dqpipe.report import compare_rewards, verdict_markdown

    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    nan_one = [_with_linear(r, math.nan) if r.name == "dq-1" else r for r in runs]
    cell = aggregate_table_iii(nan_one)["dq"]["agent"]["linear_error_m"]
    assert cell["n"] == 2 and cell["mean"] == pytest.approx(0.25)
    assert aggregate_table_iii(nan_one)["dq"]["agent"]["angle_error_rad"]["n"] == 3
    text = verdict_markdown("eq9", compare_rewards(nan_one))
    assert text.startswith("**eq9** (3 DQ and 3 Euler runs")
    assert "beyond the spread over seeds, n = 2 and 3, Welch p" in text  # linear error: 2 DQ runs
    assert "angle error 0.700 against 1.400 rad (DQ better by 0.700 rad, beyond the spread over seeds, Welch p" in text


def test_seeds_that_all_measured_alike_are_no_spread_to_be_beyond(tmp_path):
    """Regression: DQ at 0.00 and Euler at 0.02 grasp success on every seed (one episode in 50) read "Euler beats DQ
    beyond the spread over seeds", where neither side has any spread (Welch's p is NaN)."""
    from dqpipe.report import compare_rewards, verdict_markdown

    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    alike = [dataclasses.replace(r, eval={**r.eval, "grasp": {"success_rate": 0.0 if r.reward == "dq" else 0.02}})
             for r in runs]
    grasp = compare_rewards(alike)["grasp_success_rate"]
    assert grasp["seeds_alike"] and grasp["beyond_seed_spread"] is None and math.isnan(grasp["welch_p"])
    text = verdict_markdown("eq9", compare_rewards(alike))
    assert "grasp success 0.00 against 0.02 (Euler better by 0.02, every seed alike on both sides: no spread over seeds)" in text
    assert "beats DQ" not in text
    assert compare_rewards(runs)["grasp_success_rate"]["seeds_alike"] is False


def test_aggregate_json_is_strict_json_and_the_held_out_objects_get_their_own_paragraphs(tmp_path):
    """Welch's p of a one-run side is NaN: aggregate.json wrote a bare NaN that strict parsers refuse. The held-out
    split gets a DQ-vs-Euler verdict and a paragraph against blind; a reward without held-out runs is said so."""
    dirs = write_six_runs(tmp_path / "runs")
    one_each = [d for d in dirs if d.name in ("dq-1", "euler-1")]
    for d in one_each:  # the evaluate stage runs the baselines on the held-out objects too
        ev = json.loads((d / "metrics" / "eval.json").read_text())
        ev["held_out"]["baselines"] = {"blind": section(0.0952, 0.9, 0.0, HELD_OUT, episodes_per_object=4)}
        ev["held_out"]["baselines"]["blind"].pop("per_object")
        (d / "metrics" / "eval.json").write_text(json.dumps(ev))
    assert main(["aggregate", "--runs", *map(str, one_each), "--out", str(tmp_path / "out")]) == 0

    def refuse(constant):
        raise ValueError(constant)
    data = json.loads((tmp_path / "out" / "aggregate.json").read_text(), parse_constant=refuse)
    assert data["configurations"][0]["comparison"]["linear_error_m"]["welch_p"] is None
    text = (tmp_path / "out" / "report.md").read_text().split("## Configuration")[0]
    assert "**eq9, held-out objects** (1 DQ and 1 Euler runs" in text
    assert ("**eq9, held-out objects, against the blind (one fixed pose) baseline** (the same episodes; means over "
            "runs): DQ: linear error 0.200 against 0.095 m (blind better; one run)") in text
    no_euler_held_out = write_run(tmp_path / "runs2" / "euler-1", reward="euler", seed=1, held_out=False)
    assert main(["aggregate", "--runs", str(dirs[0]), str(no_euler_held_out), "--out", str(tmp_path / "out2")]) == 0
    assert "**eq9, held-out objects:** no verdict: it needs runs of both rewards." in (tmp_path / "out2" / "report.md").read_text()


def test_the_verdict_names_the_side_with_one_run():
    from dqpipe.report import verdict_markdown

    def comparison(dq, euler):
        return {"linear_error_m": {"dq": dq, "euler": euler, "dq_mean": float(np.mean(dq)), "euler_mean": float(np.mean(euler)),
                                   "difference": float(np.mean(dq) - np.mean(euler)), "wins": True,
                                   "beyond_seed_spread": None, "welch_p": math.nan}}
    one_dq = verdict_markdown("progress", comparison([0.01], [0.1, 0.2, 0.3]))
    assert "(DQ better by 0.190 m, one DQ run)" in one_dq and one_dq.endswith(
        "with one DQ run: no spread over seeds to judge it against.")
    assert "one run on a side" in verdict_markdown("progress", comparison([0.01], [0.1]))


@pytest.mark.parametrize("p, text", [(0.3, "0.3"), (0.16, "0.16"), (0.072, "0.072"), (0.0496, "0.0496"),
                                     (0.0504, "0.0504"), (0.0449, "0.045"), (3.1e-9, "3.1e-09"),
                                     (0.04996, "0.04996"), (0.0499949, "0.04999"), (0.05000001, "0.05000001")])
def test_a_p_value_is_never_rounded_across_the_level_the_verdict_uses(p, text):
    from dqpipe.report.aggregate import p_text

    assert p_text(p) == text


def test_a_wrapped_euler_baseline_gets_its_own_rows_and_verdict_beside_the_paper_s(tmp_path):
    """reward: euler_wrapped (the Euler baseline without the seam at roll π) is a third reward: its runs get rows
    of their own in Table III, with no paper figure, and a verdict of their own; the paper's DQ-vs-Euler verdict
    stands as it was."""
    from dqpipe.report import build_aggregate, compare_rewards, verdict_markdown

    runs = [load_run(d) for d in write_six_runs(tmp_path / "runs")]
    wrapped = [dataclasses.replace(r, name=r.name.replace("euler", "wrapped"), reward="euler_wrapped")
               for r in runs if r.reward == "euler"]
    report = build_aggregate(runs + wrapped, tmp_path / "out").read_text()
    assert verdict_markdown("eq9", compare_rewards(runs)) in report
    against = verdict_markdown("eq9, against Euler (wrapped)", compare_rewards(runs + wrapped, other="euler_wrapped"),
                               "euler_wrapped")
    assert against in report and against.startswith("**eq9, against Euler (wrapped)** (3 DQ and 3 Euler (wrapped) runs")
    assert "DQ beats Euler (wrapped) beyond the spread over seeds" in against
    assert "| grasp success | Euler (wrapped) | — |" in report


def test_run_table_has_one_row_per_run_from_its_metrics(tmp_path):
    from dqpipe.report import RUN_TABLE_COLUMNS

    dirs = write_six_runs(tmp_path / "runs")[:2]
    # Pre-training's best checkpoint is chosen by pose success first: its error need not be the lowest of the rounds.
    summary_file = dirs[0] / "metrics" / "pretrain" / "summary.json"
    summary = json.loads(summary_file.read_text())
    summary["best"]["linear_error_m"] = 0.2345
    summary_file.write_text(json.dumps(summary))
    out = tmp_path / "table.csv"
    assert main(["table", "--runs", *map(str, dirs), "--out", str(out)]) == 0
    import csv as _csv

    rows = list(_csv.DictReader(out.open()))
    assert [r["run"] for r in rows] == [d.name for d in dirs]
    assert list(rows[0]) == list(RUN_TABLE_COLUMNS)
    assert float(rows[0]["linear_error_m"]) == pytest.approx(LINEAR["dq"][0], abs=1e-4)
    assert float(rows[0]["blind_linear_error_m"]) == pytest.approx(0.0921, abs=1e-4)
    assert float(rows[0]["shuffled_images_linear_error_m"]) == pytest.approx(0.1357, abs=1e-4)
    assert rows[0]["reward_form"] == "eq9" and rows[0]["steps"] == str(201 + 101)
    assert rows[0]["pretrain_object"] == TRAIN_OBJECTS[1] and rows[0]["finetune_keeps_buffer"] in ("True", "False")
    assert float(rows[0]["gamma"]) == pytest.approx(0.99) and float(rows[0]["error_cost"]) == 0.0
    assert rows[0]["encoder"] == "critic" and rows[0]["aux_frame"] == rows[0]["aux_snapshots"] == ""  # no aux head
    assert rows[0]["encoder_pool"] == "flatten"  # the default before the param existed
    assert rows[0]["warmup_yaw_offset_rad"] == ""  # random warm-up: no demonstrations to turn
    assert float(rows[0]["wall_time_s"]) == 2 * 100.0 + 12.5  # both stages' every session, and evaluation
    assert rows[0]["wall_time_s"] == "212.5"  # to the tenth it was rounded to, not "212.5000"
    # Regression: the column was the lowest validation error of any round (0.2000 here), not the checkpoint's.
    assert rows[0]["pretrain_best_validation_linear_error_m"] == "0.2345"
    assert rows[0]["pretrain_final_validation_linear_error_m"] == "0.2000"
    assert main(["table", "--runs", str(tmp_path / "nope"), "--out", str(out)]) == 2  # one line, no traceback


@pytest.mark.parametrize("pretrain, train, cell", [
    ("025_mug", ["025_mug", "061_foam_brick"], "025_mug"),                       # a params.yaml before lists
    (["025_mug"], ["025_mug", "061_foam_brick"], "025_mug"),
    (["025_mug", "011_banana"], ["025_mug", "011_banana", "061_foam_brick"], "025_mug+011_banana"),
    (["061_foam_brick", "025_mug"], ["025_mug", "061_foam_brick"], "all train"),
])
def test_run_table_names_the_pretraining_objects(pretrain, train, cell):
    from dqpipe.report.aggregate import _pretrain_objects

    assert _pretrain_objects({"pretrain": pretrain, "train": train}) == cell


def test_per_object_puts_runs_side_by_side_beside_the_first_runs_baselines(tmp_path, capsys):
    first = write_run(tmp_path / "a", linear=0.11)
    write_run(tmp_path / "b", linear=0.22, held_out=False)
    per_object_file = first / "metrics" / "eval_per_object.json"
    data = json.loads(per_object_file.read_text())
    data["train"]["blind"] = {o: {"reach": {"linear_error_m": {"mean": 0.09}}} for o in TRAIN_OBJECTS[:1]}
    per_object_file.write_text(json.dumps(data))

    header, rows = per_object_rows([tmp_path / "a", tmp_path / "b"], metric="linear_error_m")
    assert header == ["object", "a", "b", "blind", "oracle"]
    assert [row[0] for row in rows] == list(TRAIN_OBJECTS)
    assert rows[0][1:3] == [pytest.approx(0.11), pytest.approx(0.22)]  # the files' own per-object means
    assert rows[1][1:3] == [pytest.approx(0.12), pytest.approx(0.23)]
    assert rows[0][3] == pytest.approx(0.09) and rows[1][3] is None  # no blind figure for that object
    assert rows[0][4] == pytest.approx(0.0123)

    assert main(["per-object", "--runs", str(tmp_path / "a"), str(tmp_path / "b"), "--metric", "grasp_success"]) == 0
    out = capsys.readouterr().out
    assert "| 061_foam_brick | 0.750 | 0.750 | — | 1.000 |" in out
    # A split a run lacks, and a missing run, each give one line naming the fix.
    assert main(["per-object", "--runs", str(tmp_path / "b"), "--split", "held_out"]) == 2
    assert main(["per-object", "--runs", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "pick --split train" in err and "dvc repro evaluate" in err


def test_run_table_row_names_a_missing_file_of_the_run_in_one_line(tmp_path):
    from dqpipe.errors import AssetError
    from dqpipe.report.aggregate import run_table_row

    run_dir = write_six_runs(tmp_path / "runs")[0]
    (run_dir / "metrics" / "finetune" / "summary.json").unlink()
    with pytest.raises(AssetError, match=r"metrics/finetune/summary.json not found: run `dvc repro finetune` first"):
        run_table_row(run_dir)
    (run_dir / "params.yaml").unlink()
    with pytest.raises(AssetError, match=r"params.yaml not found: copy the run's params.yaml beside its metrics/"):
        run_table_row(run_dir)


def test_welch_p_of_a_constant_sample_is_quiet():
    """A seed-constant figure (held-out grasp 0.02 on both Euler seeds) made scipy print a precision-loss
    warning under every `scripts/paper-table`; the p it gives is right."""
    import warnings

    from dqpipe.report.statistics import welch_p

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert welch_p([0.02, 0.02], [0.12, 0.08]) == pytest.approx(0.156, abs=0.001)
        # Neither sample varies: the test has no spread to weigh the difference against (scipy said p = 0).
        assert math.isnan(welch_p([0.02, 0.02, 0.02], [0.0, 0.0, 0.0]))


def test_fig_4_bars_of_sections_without_an_episode_count_get_their_wilson_interval():
    """eval.json's held-out and oracle sections hold no ``episodes`` of their own: their bars took a Wilson
    interval over 0 episodes, i.e. none. Their count is their reach error's n."""
    from dqpipe.report.figures import episode_count
    from dqpipe.report.statistics import wilson_interval

    held_out = {"reach": {"linear_error_m": {"mean": 0.1, "n": 50}}, "grasp": {"success_rate": 0.2}}
    assert episode_count(held_out) == 50 and episode_count({"episodes": 4, **held_out}) == 4
    low, high = wilson_interval(0.2, episode_count(held_out))
    assert 0.1 < low < 0.2 < high < 0.35


# ---------------------------------------------------------------------------------------------------------------
# Bad input: one line that names the file and the fix, and nothing written.

def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("window", ["0", "-3", "x"])
def test_aggregate_refuses_a_window_below_one_episode_before_reading_anything(tmp_path, capsys, window):
    run = write_run(tmp_path / "run")
    out = tmp_path / "aggregate"
    with pytest.raises(SystemExit) as info:
        main(["aggregate", "--runs", str(run), "--out", str(out), "--window", window])
    assert info.value.code == 2
    assert "argument --window" in capsys.readouterr().err and not out.exists()


def test_aggregate_refuses_an_unknown_reward_form_naming_the_known_ones(tmp_path, capsys):
    from dqpipe.config import REWARD_FORMS

    run = write_run(tmp_path / "run")
    out = tmp_path / "aggregate"
    with pytest.raises(SystemExit) as info:
        main(["aggregate", "--runs", str(run), "--out", str(out), "--reward-form", "eq99"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "argument --reward-form" in err and all(f in err for f in REWARD_FORMS)
    assert "no evaluated runs" not in err and not out.exists()


@pytest.mark.parametrize("text", ["seed: [1\nreward: dq\n", "- 1\n- 2\n"])
def test_a_run_s_malformed_params_yaml_is_one_line_naming_it(tmp_path, capsys, text):
    run = write_run(tmp_path / "run")
    (run / "params.yaml").write_text(text)
    out = tmp_path / "aggregate"
    assert main(["aggregate", "--runs", str(run), "--out", str(out)]) == 2
    err = _one_error_line(capsys)
    assert f"{run}/params.yaml" in err and "restore it from git" in err and not out.exists()


@pytest.mark.parametrize("row, problem", [("30,3,abc,10,x,0,0,0,0.3,0.5", "line 4, column 'return': 'abc' is not a number"),
                                          ("30,3", "line 4 has fewer cells than its header"),
                                          ("30,3,1.0,10,x,0,0,0,0.3,0.5,40,4", "line 4 has more cells than its header")])
def test_a_non_numeric_metrics_cell_is_one_line_naming_the_file_line_and_column(tmp_path, row, problem):
    run = write_run(tmp_path / "run")
    episodes = run / "metrics" / "pretrain" / "episodes.csv"
    lines = episodes.read_text().splitlines()
    lines[3] = row  # the third episode: line 4 of the file
    episodes.write_text("\n".join(lines) + "\n")
    with pytest.raises(AssetError) as info:
        read_training_curve(run / "metrics")
    message = str(info.value)
    assert "\n" not in message and f"{episodes} {problem}" in message
    assert "dvc repro pretrain" in message


@pytest.mark.parametrize("text", ["[1, 2]", '{"workspace": {}}', '[{"rev": "x", "experiments": [1]}]',
                                  '[{"rev": "x", "data": "y"}]', '[{"rev"'])
def test_an_experiments_file_that_is_not_dvc_exp_show_json_is_one_line(tmp_path, capsys, text):
    exp = tmp_path / "exp.json"
    exp.write_text(text)
    out = tmp_path / "aggregate"
    assert main(["aggregate", "--experiments", str(exp), "--out", str(out)]) == 2
    err = _one_error_line(capsys)
    assert str(exp) in err and f"dvc exp show --json > {exp}" in err and not out.exists()


@pytest.mark.parametrize("text", ["stages: [x\n  y: {\n", "- 1\n", "stages: [1, 2]\n", "stages:\n  evaluate: 3\n"])
def test_a_malformed_lock_is_one_line_and_leaves_the_old_report(tmp_path, text):
    run = write_run(tmp_path / "run")
    out = tmp_path / "reports"
    build_report(run / "metrics", out, PARAMS, repo_root=tmp_path)
    before = (out / "report.md").read_text()
    (run / "dvc.lock").write_text(text)
    with pytest.raises(AssetError) as info:
        build_report(run / "metrics", out, PARAMS, repo_root=tmp_path, lock_path=run / "dvc.lock")
    message = str(info.value)
    assert "\n" not in message and f"{run}/dvc.lock" in message and "git checkout --" in message
    assert (out / "report.md").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reports", "run"]  # no temp folder left behind
