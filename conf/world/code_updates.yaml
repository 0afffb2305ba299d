# @package _global_
# The published code's updates alone: 16 single-transition Adam steps per decision.
world_name: code_updates
agent:
  updates_per_decision: 16
  update_batch: 1
