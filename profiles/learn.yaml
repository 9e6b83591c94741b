# The learning configuration (ours, not the paper's): the progress reward form, an encoder trained by an aux
# head that locates the target in the TCP's frame (read by the actor; the asymmetric critic reads detached
# features), pre-training on all ten training objects, oracle demonstrations as the warm-up, one update per env
# step, a smaller initial entropy coefficient, fine-tuning that keeps the pre-training replay buffer, and a
# per-step cost of the remaining error (without it pre-training collapsed: see src/dqpipe/rewards.py), and an aux
# head trained on posed scenes (src/dqpipe/learn/snapshots.py) so that it cannot memorise the episodes' yaws.
# Apply after a budget profile: `python -m dqpipe.profile short learn`.
# Every key here exists in params.yaml. Short-budget evidence for each choice: results/short-budget/table.csv.
reward_form: progress
reward_params:
  error_cost: 1.0                    # short budget, seed 1: 0.043 m, grasp 76 % (0 collapsed to 232 mm mid pre-training)
objects:
  # The ids of objects.train, spelled out: a keyword meaning "the training subset" would make the pretrain
  # stage depend on objects.train and re-run it whenever the fine-tuning subset changes. With the paper's
  # single round can, every yaw is a target and the yaw can only be learned in fine-tuning's few episodes
  # (short budget: 0.045 m / 0.88 rad; all ten: 0.028 m / 0.84 and 0.033 m / 0.58 rad, seeds 1 and 2).
  pretrain:
    - 002_master_chef_can
    - 003_cracker_box
    - 004_sugar_box
    - 005_tomato_soup_can
    - 006_mustard_bottle
    - 010_potted_meat_can
    - 011_banana
    - 025_mug
    - 061_foam_brick
    - 077_rubiks_cube
sac:
  train_freq: 1
  encoder: aux_only                  # with the critic's gradient too (aux), the aux loss on ten objects stayed 3-4x higher
  aux_frame: tcp                     # seeds 1, 2: 0.025 / 0.029 m, grasp 0.82 / 0.78 (base frame: 0.028 / 0.033 m, 0.80 / 0.64)
  aux_snapshots: 6000                # the aux head learns from 6 000 posed scenes per stage, not the replay batch: seeds 1, 2
                                     # 0.492 / 0.514 rad, 0.030 / 0.040 m (replay batch: 0.781 / 0.718 rad, 0.025 / 0.029 m)
  warmup: oracle
  initial_ent_coef: 0.1
finetune:
  keep_replay_buffer: true           # with a fresh buffer, fine-tuning's first updates overfit a few hundred transitions
