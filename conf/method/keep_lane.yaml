# @package _global_
# No learning: never change lanes.
defaults:
  - override /rules: "off"
method:
  name: keep_lane
