# @package _global_
# The published code's commented-out gap rule beside the trajectory filter (either vetoes).
world_name: gap_rule
env:
  rules:
    check: both
