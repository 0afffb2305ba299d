# @package _global_
# The published code's world (docs/paper.md, "The code as it ran"): every option of it that the
# environment has, on the fast core. Pair it with agent=original_code for the code's learner.
#   python -m pipelines.train env=original_code agent=original_code method=rule_dqn
defaults:
  - override /reward: original_code   # r_co = -20, vetoed requests charged r_ch3
env:
  ego_speed_rule: original_code       # target lane only, 20 m centre to centre, hold, 1 s path
  traffic_sees_ego: false             # the simulator's cars did not yield to the ego
  struck_cars_stay: true              # cars stay on the road after contact
  collision_shape: box                # |dx| < 5.5 m and |dy| < 2.5 m
  episode_time_limit_s: 900           # the code's test cap (15 min): wrecks can block a lap
