# @package _global_
# Cars stay on the road after contact and brake to a stop (chain collisions possible); a
# 15 min lap cap, since a wreck ahead can hold an ego that keeps its lane for good.
world_name: struck_stay
env:
  struck_cars_stay: true
  episode_time_limit_s: 900
