# Issue 11's targets for the paper-budget grid, checked by `python -m dqpipe.report aggregate --targets`
# (scripts/paper-table passes this file): each bounds the mean over a configuration's runs of one reward.
- reward_form: progress   # the learning form
  reward: dq
  seeds: 3
  measures:
    linear_error_m: {at_most: 0.02}       # m
    angle_error_rad: {at_most: 0.10}      # rad
    grasp_success_rate: {at_least: 0.90}
    wall_time_s: {at_most: 3600}          # s: one run, two side by side on this 2-core machine
