# @package _global_
# The published code's charge for a vetoed request alone (r_ch3 for a cancelled change).
world_name: charge_vetoed
env:
  reward_overrides:
    charge_vetoed_requests: true
