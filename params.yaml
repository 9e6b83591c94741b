# dqpipe parameters: the one place every stage reads its settings from.
# Units: metres, radians, kilograms, seconds. Validated by src/dqpipe/config.py.
# The shortened CI profile (profiles/ci.yaml) overrides some of these values and nothing else.

seed: 1            # every random source derives from this integer
reward: dq         # pose-error representation: dq (the paper's dual quaternions) | euler (the paper's baseline) | euler_wrapped (it without the seam at roll π)
reward_form: eq9   # eq9 (the paper's Eq. 9) | progress (potential-based: k·(E(t-1) - E(t)), E = λr·θ + λd·d)
workers: 0         # processes at once (0: one per CPU) for the evaluation's episodes, the training's validation
                   # rounds and posed scenes; no result depends on it, so no stage re-runs when it changes

assets:
  # Upstream sites; point them at an offline mirror with file:// URLs (see README).
  ycb_base_url: http://ycb-benchmarks.s3-website-us-east-1.amazonaws.com/data
  robotiq_base_url: https://github.com/ros-industrial-attic/robotiq/archive
  robotiq_commit: 45196f6558fe8ba9d89bc8a105396c68c3e7e892   # a full sha: a branch or tag would move
  timeout_s: 60.0
  # The YCB objects fetched, converted and checked in the scene: all (dqpipe/assets/ycb_objects.csv) or a list.
  # objects: below chooses among them, so changing the training subset re-runs no pre-training.
  objects: all

objects:
  pretrain: 002_master_chef_can      # the object of pre-training (the paper: one; a list of ids for several)
  train:                             # the fine-tuning subset (includes the pre-training object)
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
  held_out:                          # never trained on; evaluated separately
    - 019_pitcher_base
    - 021_bleach_cleanser
    - 024_bowl
    - 035_power_drill
    - 037_scissors

convert:
  decomposition: vhacd               # vhacd | coacd
  render_triangles: 2000             # render-mesh triangle budget per object
  vhacd_resolution: 100000
  drop_seconds: 1.5                  # length of the settling drop test
  drop_height_m: 0.02
  render_texture_px: 1024            # render texture's longer side at most (the scans' are 4096); 0: the scan's own
  coacd_threshold: 0.08              # decomposition: coacd only: concavity tolerance (relative to the object's size)
  coacd_max_hulls: 32                # decomposition: coacd only: most convex hulls per object
  contact:                           # every object's contact properties, in its URDF (PyBullet's meanings)
    lateral_friction: 0.8
    rolling_friction: 0.0
    spinning_friction: 0.0
    restitution: 0.0

scene:
  table_size_m: [1.2, 1.0, 0.05]
  table_top_z_m: 0.75                # world z of the table top
  ground_z_m: 0.0                    # world z of the ground under the table: where a dropped object lands (no camera sees it)
  robot_base_xyz_m: [0.0, 0.0, 0.75] # UR5e base on the table
  spawn_center_xy_m: [0.0, -0.5]     # object spawn region, robot base frame
  spawn_half_extent_m: [0.12, 0.10]
  light_meshes: true                 # render the arm with its collision meshes
  table_friction: 1.0                # the table top's Coulomb friction (PyBullet's lateralFriction)
  finger_pad_friction: 1.0           # the same for the fingers' links (the objects': convert.contact)
  camera_resolution: 84              # square images, pixels
  camera_fov_deg: 42.0               # D435i colour sensor's vertical FOV (square crop)
  depth_near_m: 0.05
  depth_far_m: 2.0

env:
  max_steps: 40
  action_space: pose                 # pose (6-D) | position (3-D, orientation fixed)
  max_step_m: 0.05
  max_step_rad: 0.1
  physics_substeps: 24               # PyBullet steps (1/240 s) per env step: 10 Hz control
  home_tcp_xyz_m: [0.0, -0.45, 0.35] # TCP at reset and after a grasp, robot base frame, tool down
  home_tcp_yaw_rad: 0.0
  home_joint_noise_rad: 0.02         # uniform noise on each joint at reset
  grasp_depth_m: 0.06                # TCP this far below the object top (at most half its height); why 0.06: benchmarks/RESULTS.md
  min_tcp_height_m: 0.05             # TCP never below table top + this (the open fingers reach 29-31 mm below it)
  max_object_tilt_rad: 0.5           # beyond this the object counts as knocked over (counted, never an episode end; never under reach_object: static)
  reach_object: static               # static: held in place while reaching, as the authors' 50 kg objects | dynamic
  max_joint_step_rad: 0.3            # an IK solution moving a joint further in one step is refused (UR5e: ~π rad/s)
  workspace_low_xy_m: [-0.35, -0.85] # goals are clipped to this box (base frame) ...
  workspace_high_xy_m: [0.35, -0.15]
  max_tcp_height_m: 0.5              # ... and below this height (the floor is min_tcp_height_m)
  symmetric_target: home             # home: the equivalent grasp nearest the home yaw, fixed | nearest: nearest the TCP, every step

reward_params:
  eta: 3.0
  lambda_r: 0.3183098861837907       # 1/pi
  lambda_d: 3.5
  progress_scale: 30.0               # k of the progress form
  improvement_tolerance: 1.0e-4      # Eq. 9: θ (rad) and d must shrink by more than this to count
  contact_penalty: 1.0               # progress form: cost of a step touching the table (Eq. 9 has none)
  error_cost: 0.0                    # progress form: cost per step of the remaining weighted error E (see rewards.py)

sac:
  learning_rate: 0.0003
  batch_size: 256
  buffer_size: 15000
  learning_starts: 5000
  train_freq: 3
  gradient_steps: 1
  gamma: 0.99
  tau: 0.005
  device: auto                       # auto | cpu | cuda
  features_dim: 50                   # image encoder output, shared by actor and critics
  encoder_channels: 32               # conv filters, all cameras together (keypoints: a multiple of 3)
  encoder_pool: flatten              # flatten (all positions into a linear layer) | keypoints (per-camera soft keypoints + covariance)
  augment: true                      # DrQ random shifts of the images
  precision: auto                    # auto (bf16 where the hardware has it) | bf16 | fp32
  asymmetric: true                   # the critics also see the true target pose (simulation only)
  torch_threads: 2
  encoder: critic                    # critic (encoder trained by the critic loss) | aux (+ target-pose head) | aux_only (by that head alone) | state (actor sees the target)
  aux_weight: 1.0                    # weight of the aux head's loss beside the critic loss
  aux_frame: base                    # the aux head estimates the target in the base frame | tcp (relative to the TCP, then composed)
  warmup: random                     # the first learning_starts steps: random actions | oracle (noisy demonstrations)
  warmup_noise: 0.1                  # std of the oracle warm-up's action noise (at 0.3 the demos never descend: 97 mm final error)
  warmup_yaw_offset_rad: 0.0         # oracle demos aim at the target turned by a random yaw up to this (the gripper's yaw then tells nothing)
  aux_snapshots: 0                   # aux head trained on this many posed scenes per stage (0: on the replay batch)
  aux_snapshot_frames: 4             # TCP poses per posed scene
  aux_snapshot_yaw_offset_rad: 1.57  # posed TCP yaw = target's ± uniform this
  aux_snapshot_position_noise_m: 0.02
  aux_snapshot_tilt_rad: 0.1
  initial_ent_coef: 1.0              # SAC's α at the start, then auto-tuned (SB3's default: 1)
  overlap: false                     # collect the next rollout while this one's updates run (one rollout of policy lag)

pretrain:
  steps: 43500
  eval_every: 5000
  eval_episodes: 50

finetune:
  steps: 16500
  keep_replay_buffer: false
  eval_every: 5000
  eval_episodes: 50
  warmup: policy                     # the steps before the first update: policy (the pre-trained agent) | oracle (noisy demonstrations)
  warmup_steps: 256                  # at least sac.batch_size

evaluate:
  episodes: 50
  episode_seed: 20240501             # fixed episode list: the same for every reward and training seed
  success_thresholds_m: [0.01, 0.02, 0.05]
  success_threshold_rad: 0.1
  blind_episodes: 200                # the blind baseline's fixed pose is fitted to this many other episodes
  grasp:                             # the manipulation task after each episode (metres, m/s, seconds simulated)
    close_seconds: 2.5               # close until each finger touches something or reaches its limit
    lift_m: 0.10                     # then lift straight up, then carry home along a straight line
    carry_speed_m_s: 0.2
    waypoint_m: 0.01                 # IK waypoints of the lift and carry at most this far apart
    hold_seconds: 1.0                # hold still at home, then judge:
    min_fingers: 2                   # success: this many fingers on the object, which touches nothing else,
    min_lift_m: 0.05                 # and is this much higher than it started
