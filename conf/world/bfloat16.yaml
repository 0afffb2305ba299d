# @package _global_
# The optional speed mode alone: the network's matrix products in bfloat16 (agent.precision),
# parameters, Adam, the loss and the test stage in float32. Not a world of the published code.
world_name: bfloat16
agent:
  precision: bfloat16
