# @package _global_
# The published code's staged epsilon alone (0.9 decay to 0.3 at once, floors 0.1 and 0.03).
world_name: staged_epsilon
agent:
  epsilon:
    schedule: staged
