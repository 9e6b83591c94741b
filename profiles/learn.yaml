# The learning configuration (ours, not the paper's): the progress reward form, an encoder that learns to
# locate the target (aux head, read by the actor), oracle demonstrations as the warm-up, one update per
# env step and a smaller initial entropy coefficient. Apply after a budget profile: `python -m dqpipe.profile short learn`.
# Every key here exists in params.yaml.
reward_form: progress
sac:
  train_freq: 1
  encoder: aux
  warmup: oracle
  initial_ent_coef: 0.1
