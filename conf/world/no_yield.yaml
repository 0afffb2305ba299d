# @package _global_
# The published code's traffic as the ego met it: followers' IDM and MOBIL ignore the ego.
world_name: no_yield
env:
  traffic_sees_ego: false
