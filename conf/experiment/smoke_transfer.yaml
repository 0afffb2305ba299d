# @package _global_
# The transfer sweep at toy scale (CI): the smoke_claims keys (300 m laps, 2 training and 2 test
# laps, the smoke learner), so its default world's train runs are smoke_claims' (and smoke's),
# trained in the default and the sumo world and tested in both cores, 2 seeds.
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
      world: default,sumo
      test.traffic_core: fast,sumo
      method: dqn,rule_dqn
      seed: 0,1
