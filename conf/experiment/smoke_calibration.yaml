# @package _global_
# The calibration sweep at toy scale: 300 m laps, one test lap, two densities.
#   python -m pipelines.train --multirun experiment=smoke_calibration
defaults:
  - override /env: smoke
experiment_name: smoke_calibration
test:
  episodes: 1
progress: false
hydra:
  sweeper:
    params:
      method: keep_lane,rules_only
      env.traffic_density: 5,20
      env.traffic_speed_range: choice([13.0,21.0],[18.0,24.0])
      env.traffic_sees_ego: true,false
      seed: 0
