# The learning configuration (ours, not the paper's): the progress reward form, an encoder that learns to
# locate the target (aux head, read by the actor), oracle demonstrations as the warm-up, one update per
# env step, a smaller initial entropy coefficient, fine-tuning that keeps the pre-training replay buffer, and a
# per-step cost of the remaining error (without it pre-training collapsed: see src/dqpipe/rewards.py).
# Apply after a budget profile: `python -m dqpipe.profile short learn`.
# Every key here exists in params.yaml.
reward_form: progress
reward_params:
  error_cost: 1.0                    # short budget, seed 1: 0.043 m, grasp 76 % (0 collapsed to 232 mm mid pre-training)
sac:
  train_freq: 1
  encoder: aux
  warmup: oracle
  initial_ent_coef: 0.1
finetune:
  keep_replay_buffer: true           # with a fresh buffer, fine-tuning's first updates overfit a few hundred transitions
