# The published code's learner (docs/paper.md, "The code as it ran"): 16 single-transition Adam
# steps per decision from one 8 + 8 draw, its staged epsilon (decayed once per decision), and
# the network as Keras built it (7,503-wide flatten). Every other key keeps its default.
updates_per_decision: 16
update_batch: 1
network: keras_as_run
epsilon:
  schedule: staged
