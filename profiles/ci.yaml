# The shortened pipeline: the full pipeline's stages and code paths, tiny budgets.
# Every key here must exist in params.yaml (checked by dqpipe.profile and tests/test_profile.py).
assets:
  objects: [005_tomato_soup_can, 061_foam_brick, 077_rubiks_cube]   # the three below, not the catalogue's 15
objects:
  pretrain: 061_foam_brick
  train: [061_foam_brick, 005_tomato_soup_can]
  held_out: [077_rubiks_cube]
convert:
  render_triangles: 500
  vhacd_resolution: 20000
  drop_seconds: 0.5
scene:
  camera_resolution: 32
env:
  max_steps: 10
sac:
  batch_size: 32
  buffer_size: 400
  learning_starts: 50
pretrain:
  steps: 200
  eval_every: 100
  eval_episodes: 2
finetune:
  steps: 100
  eval_every: 100
  eval_episodes: 2
  warmup_steps: 32
evaluate:
  episodes: 3                   # each ends in a grasp (0.5-1 s of physics); the camera check needs 2 or more
  blind_episodes: 20
