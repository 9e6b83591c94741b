# The pipeline: assets -> scene -> training -> evaluation -> report. Params live in params.yaml.
stages:
  fetch:
    cmd: python stages/fetch.py --ycb-raw data/ycb/raw --robotiq-raw data/robotiq/raw
    deps:
      - stages/fetch.py
      - src/dqpipe/__init__.py
      - src/dqpipe/assets/catalogue.py
      - src/dqpipe/assets/fetch.py
      - src/dqpipe/cli.py
      - src/dqpipe/config.py
      - src/dqpipe/errors.py
      - src/dqpipe/io.py
      - src/dqpipe/assets/ycb_objects.csv
    params:
      - assets  # assets.objects: the objects it fetches; objects.* choose among them and re-run nothing here
    outs:
      - data/ycb/raw
      - data/robotiq/raw
  convert:
    cmd: python stages/convert.py --ycb-raw data/ycb/raw --objects-dir data/ycb/objects --objects-manifest data/ycb/objects.json
    deps:
      - stages/convert.py
      - src/dqpipe/__init__.py
      - src/dqpipe/assets/catalogue.py
      - src/dqpipe/assets/ycb_objects.csv
      - src/dqpipe/assets/mesh.py
      - src/dqpipe/assets/resting.py
      - src/dqpipe/assets/ycb.py
      - src/dqpipe/cli.py
      - src/dqpipe/config.py
      - src/dqpipe/errors.py
      - src/dqpipe/io.py
      - src/dqpipe/physics.py
      - data/ycb/raw
    params:
      - assets.objects
      - convert
    outs:
      - data/ycb/objects
      - data/ycb/objects.json
  scene:
    cmd: python stages/scene.py --robotiq-raw data/robotiq/raw --objects-manifest data/ycb/objects.json --out-dir data/scene --previews-dir plots/scene
    deps:
      - stages/scene.py
      - src/dqpipe/__init__.py
      - src/dqpipe/assets/catalogue.py
      - src/dqpipe/assets/ycb_objects.csv
      - src/dqpipe/assets/robot.py
      - src/dqpipe/cli.py
      - src/dqpipe/config.py
      - src/dqpipe/dq.py
      - src/dqpipe/env.py
      - src/dqpipe/errors.py
      - src/dqpipe/euler.py
      - src/dqpipe/io.py
      - src/dqpipe/kinematics.py
      - src/dqpipe/oracle.py
      - src/dqpipe/physics.py
      - src/dqpipe/rewards.py
      - src/dqpipe/scene.py
      - src/dqpipe/sim
      - src/dqpipe/task.py
      - data/robotiq/raw
      - data/ycb/objects
      - data/ycb/objects.json
    params:
      - seed
      - assets.objects
      - scene
      - env
    outs:
      - data/scene
      - plots/scene
  pretrain:
    cmd: python stages/pretrain.py --scene-dir data/scene --objects-manifest data/ycb/objects.json --run-dir models/pretrain --metrics-dir metrics/pretrain
    deps:
      - stages/pretrain.py
      - src/dqpipe/__init__.py
      - src/dqpipe/assets/catalogue.py
      - src/dqpipe/assets/ycb_objects.csv
      - src/dqpipe/cli.py
      - src/dqpipe/compute_record.py
      - src/dqpipe/config.py
      - src/dqpipe/dq.py
      - src/dqpipe/env.py
      - src/dqpipe/errors.py
      - src/dqpipe/euler.py
      - src/dqpipe/evaluate.py
      - src/dqpipe/io.py
      - src/dqpipe/kinematics.py
      - src/dqpipe/learn
      - src/dqpipe/manipulation.py
      - src/dqpipe/oracle.py
      - src/dqpipe/physics.py
      - src/dqpipe/rewards.py
      - src/dqpipe/sim
      - src/dqpipe/stats.py
      - src/dqpipe/task.py
      - src/dqpipe/workers.py
      - data/scene
      - data/ycb/objects
      - data/ycb/objects.json
    params:
      - seed
      - reward
      - reward_form
      - objects.pretrain
      - scene
      - env
      - reward_params
      - sac
      - pretrain
      - evaluate.episode_seed
      - evaluate.success_thresholds_m
      - evaluate.success_threshold_rad
    outs:
      # persist: the last finished run stays until the next one replaces it whole; an unfinished run resumes
      # from its own work folder, models/.pretrain.work/ (src/dqpipe/learn/train.py)
      - models/pretrain:
          persist: true
    metrics:
      - metrics/pretrain/summary.json:
          cache: false
          persist: true
    plots:
      - metrics/pretrain/episodes.csv:
          cache: false
          persist: true
          x: step
          y: return
      - metrics/pretrain/validation.csv:
          cache: false
          persist: true
          x: step
          y: linear_error_m
  finetune:
    cmd: python stages/finetune.py --scene-dir data/scene --objects-manifest data/ycb/objects.json --pretrain-dir models/pretrain --run-dir models/finetune --metrics-dir metrics/finetune
    deps:
      - stages/finetune.py
      - src/dqpipe/__init__.py
      - src/dqpipe/assets/catalogue.py
      - src/dqpipe/assets/ycb_objects.csv
      - src/dqpipe/cli.py
      - src/dqpipe/compute_record.py
      - src/dqpipe/config.py
      - src/dqpipe/dq.py
      - src/dqpipe/env.py
      - src/dqpipe/errors.py
      - src/dqpipe/euler.py
      - src/dqpipe/evaluate.py
      - src/dqpipe/io.py
      - src/dqpipe/kinematics.py
      - src/dqpipe/learn
      - src/dqpipe/manipulation.py
      - src/dqpipe/oracle.py
      - src/dqpipe/physics.py
      - src/dqpipe/rewards.py
      - src/dqpipe/sim
      - src/dqpipe/stats.py
      - src/dqpipe/task.py
      - src/dqpipe/workers.py
      - data/scene
      - data/ycb/objects
      - data/ycb/objects.json
      - models/pretrain
    params:
      - seed
      - reward
      - reward_form
      - objects.train
      - scene
      - env
      - reward_params
      - sac
      - finetune
      - evaluate.episode_seed
      - evaluate.success_thresholds_m
      - evaluate.success_threshold_rad
    outs:
      - models/finetune:
          persist: true
    metrics:
      - metrics/finetune/summary.json:
          cache: false
          persist: true
    plots:
      - metrics/finetune/episodes.csv:
          cache: false
          persist: true
          x: step
          y: return
      - metrics/finetune/validation.csv:
          cache: false
          persist: true
          x: step
          y: linear_error_m
  evaluate:
    cmd: python stages/evaluate.py --scene-dir data/scene --objects-manifest data/ycb/objects.json --model models/finetune/best_model.zip --metrics-dir metrics
    deps:
      - stages/evaluate.py
      - src/dqpipe/__init__.py
      - src/dqpipe/assets/catalogue.py
      - src/dqpipe/assets/ycb_objects.csv
      - src/dqpipe/cli.py
      - src/dqpipe/compute_record.py
      - src/dqpipe/config.py
      - src/dqpipe/dq.py
      - src/dqpipe/env.py
      - src/dqpipe/errors.py
      - src/dqpipe/euler.py
      - src/dqpipe/evaluate.py
      - src/dqpipe/io.py
      - src/dqpipe/kinematics.py
      - src/dqpipe/learn/agent.py
      - src/dqpipe/learn/buffer.py
      - src/dqpipe/learn/compute.py
      - src/dqpipe/learn/encoder.py
      - src/dqpipe/learn/policy.py
      - src/dqpipe/learn/snapshots.py
      - src/dqpipe/manipulation.py
      - src/dqpipe/oracle.py
      - src/dqpipe/physics.py
      - src/dqpipe/rewards.py
      - src/dqpipe/sim
      - src/dqpipe/stats.py
      - src/dqpipe/tables.py
      - src/dqpipe/task.py
      - src/dqpipe/workers.py
      - data/scene
      - data/ycb/objects
      - data/ycb/objects.json
      - models/finetune
    params:
      - seed
      - reward
      - reward_form
      - objects
      - scene
      - env
      - reward_params
      - sac.device
      - evaluate
    # persist: DVC deletes a stage's other outputs before it runs, and these are in no cache to restore, so a run
    # refused at once (a bad param) lost the last evaluation; the stage replaces each file whole when it ends.
    outs:
      - metrics/eval_per_object.json:
          cache: false
          persist: true
      # Not a plot: its rows are five policies on two object sets, which no single x/y line can show.
      - metrics/eval_episodes.csv:
          cache: false
          persist: true
    metrics:
      - metrics/eval.json:
          cache: false
          persist: true
  report:
    cmd: python stages/report.py --metrics-dir metrics --out-dir reports --lock dvc.lock
    deps:
      - stages/report.py
      - src/dqpipe/__init__.py
      - src/dqpipe/assets/catalogue.py
      - src/dqpipe/assets/ycb_objects.csv
      - src/dqpipe/cli.py
      - src/dqpipe/compute_record.py
      - src/dqpipe/config.py
      - src/dqpipe/errors.py
      - src/dqpipe/io.py
      - src/dqpipe/report/__init__.py
      - src/dqpipe/report/aggregate.py
      - src/dqpipe/report/cli.py
      - src/dqpipe/report/configurations.py
      - src/dqpipe/report/figures.py
      - src/dqpipe/report/inputs.py
      - src/dqpipe/report/markdown.py
      - src/dqpipe/report/paper.py
      - src/dqpipe/report/per_object.py
      - src/dqpipe/report/provenance.py
      - src/dqpipe/report/single.py
      - src/dqpipe/report/statistics.py
      - src/dqpipe/report/targets.py
      - src/dqpipe/stats.py
      - metrics/eval.json
      - metrics/eval_per_object.json
      - metrics/pretrain/episodes.csv
      - metrics/pretrain/validation.csv
      - metrics/pretrain/summary.json
      - metrics/finetune/episodes.csv
      - metrics/finetune/validation.csv
      - metrics/finetune/summary.json
    params:
      - seed
      - reward
      - reward_form
      - objects
      - env
      - reward_params
      - sac
      - pretrain
      - finetune
      - evaluate
    outs:
      - reports:
          cache: false
          persist: true  # replaced whole by the stage (dqpipe.io.atomic_dir); kept when a run is refused

# Beside each validation.csv's linear error (its stage's plot above): the other validation series, pre-training
# and fine-tuning in one plot each (x: the stage's env step).
plots:
  - validation angle error (rad):
      x: step
      y:
        metrics/pretrain/validation.csv: angle_error_rad
        metrics/finetune/validation.csv: angle_error_rad
  - validation mean return:
      x: step
      y:
        metrics/pretrain/validation.csv: mean_return
        metrics/finetune/validation.csv: mean_return
