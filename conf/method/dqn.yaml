# @package _global_
# DQN with the rule filter off in training and test.
defaults:
  - override /rules: "off"
method:
  name: dqn
