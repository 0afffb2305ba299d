# @package _global_
# The hpo_dqn search at toy scale (CI): 300 m laps, 2 training and 2 test laps, the smoke
# learner, one validation seed, 2 trials per method.
#   python -m pipelines.train --multirun experiment=smoke_hpo_dqn
defaults:
  - hpo_dqn
  - override /env: smoke
  - override /agent: dqn_fast
experiment_name: smoke_hpo_dqn
seed: 100
seeds: [100]
train:
  episodes: 2
  checkpoint_every: 1
test:
  episodes: 2
progress: false
hydra:
  sweeper:
    n_trials: 2
    n_startup_trials: 2
