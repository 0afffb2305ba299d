# @package _global_
# The network as the published code's Keras built it alone (7,503-wide flatten).
world_name: keras_network
agent:
  network: keras_as_run
