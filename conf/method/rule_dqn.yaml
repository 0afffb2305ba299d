# @package _global_
# Rule-based DQN: the rule filter vets the agent's lane changes in training and test.
defaults:
  - override /rules: "on"
method:
  name: rule_dqn
