# The paper's task with SUMO driving the traffic (lcbench/env/sumo_traffic.py): the same road,
# ego, density, speeds and window; SUMO's Krauss car following and LC2013 lane changing. The
# sumo_* keys (docs/contracts.md) choose SUMO's models. One lap per process: seeds_per_job 1.
traffic_core: sumo
