# @package _global_
# Traffic calibrated to what the paper tells (make reproduce's calibration sweep, the report's
# calibration table): desired speeds 18-24 m/s (40-54 MPH) instead of 13-21, today's density.
# There the rules-only baseline reaches 47.2 MPH, the paper's rule-based DQN's 47 (today's
# traffic: 43.4), keep-lane 43.0 (34.9: the ego is held up far less), and the 500 m window
# holds 15 cars, about the dozen the simulator's sensor fusion listed.
world_name: calibrated
env:
  traffic_speed_range: [18.0, 24.0]
