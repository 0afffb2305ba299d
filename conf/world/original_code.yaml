# @package _global_
# The published code's world and learner together: env=original_code and agent=original_code.
defaults:
  - override /env: original_code
  - override /agent: original_code
world_name: original_code
