# @package _global_
# The transfer sweep at toy scale (CI): the smoke_claims keys (300 m laps, 2 training and 2 test
# laps, the smoke learner), so its train runs and their tests in their own traffic are
# smoke_claims' (the default world's are smoke's), 2 seeds.
#   python -m pipelines.train --multirun experiment=smoke_transfer
experiment_name: smoke_transfer
env:
  lap_length_m: 300.0
agent:
  memory_size: 2000
  epsilon:
    decay: 0.99
train:
  episodes: 2
  checkpoint_every: 1
test:
  episodes: 2
progress: false
hydra:
  sweeper:
    params:
      transfer: to_sumo,from_sumo
      method: dqn,rule_dqn
      seed: 0,1
