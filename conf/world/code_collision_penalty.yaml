# @package _global_
# The published code's collision penalty alone (r_co = -20).
world_name: code_collision_penalty
env:
  reward_overrides:
    r_co: -20.0
