# @package _global_
# The claims and one-at-a-time sweeps at toy scale: 300 m laps, 2 training and 2 test laps, the
# smoke learner, a few worlds (the full published-code one and SUMO's included), 2 seeds. The
# keys are written out here, not taken from env=smoke and agent=dqn_fast, because a world may
# set its own env and agent presets, which this file's keys then override.
#   python -m pipelines.train --multirun experiment=smoke_claims
experiment_name: smoke_claims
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
      world: default,no_yield,struck_stay,original_code,sumo
      method: dqn,rule_dqn,rules_only
      seed: 0,1
