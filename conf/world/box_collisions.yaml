# @package _global_
# The published code's collision box (|dx| < 5.5 m, |dy| < 2.5 m) alone.
world_name: box_collisions
env:
  collision_shape: box
