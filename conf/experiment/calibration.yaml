# @package _global_
# No learning, minutes: the baselines over traffic density x desired-speed range x whether the
# traffic yields to the ego, 5 test laps each (seed 0). The report's calibration table shows
# what the ego meets in each: its speed, lane changes, collisions and cars in its grid.
#   python -m pipelines.train --multirun experiment=calibration
experiment_name: calibration
test:
  episodes: 5
hydra:
  sweeper:
    params:
      method: keep_lane,rules_only,mobil
      env.traffic_density: 5,10,15,20
      env.traffic_speed_range: choice([13.0,21.0],[16.0,22.0],[18.0,24.0])
      env.traffic_sees_ego: true,false
      seed: 0
