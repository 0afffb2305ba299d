# PAPER.md's task: one 6946 m lap of a 3-lane, 50 MPH highway. Keys are named as in
# docs/contracts.md; a key not set here keeps lcbench.env's default (the schema reads them).
lanes_count: 3
lane_width: 4.0
lap_length_m: 6946.0
ego_initial_speed: 5.0
ego_target_speed_mph: 49.5
speed_limit_mph: 50.0
ego_acceleration: 5.0
ego_follow_distance_m: 20.0
traffic_core: fast          # numpy traffic, same laps as highway-env's stock IDMVehicle core
