# @package _global_
# No learning: change lanes when held up by a slower car and the rule filter allows it.
defaults:
  - override /rules: "on"
method:
  name: rules_only
