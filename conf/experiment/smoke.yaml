# @package _global_
# The paper_table sweep at toy scale: 300 m laps, 2 training and 2 test episodes.
#   python -m pipelines.train --multirun experiment=smoke
defaults:
  - override /env: smoke
  - override /agent: dqn_fast
experiment_name: smoke
train:
  episodes: 2
  checkpoint_every: 1
test:
  episodes: 2
  video: true
  video_seconds: 5
progress: false
hydra:
  sweeper:
    params:
      method: rules_only,dqn,rule_dqn,keep_lane,mobil
      seed: 0,1
