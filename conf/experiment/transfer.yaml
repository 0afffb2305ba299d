# @package _global_
# Transfer between simulators: dqn and rule_dqn trained in one traffic model and tested (10 laps
# a seed) in the other, 5 seeds (conf/transfer/): to_sumo, trained in the default world
# (highway-env's IDM/MOBIL traffic on the fast core) and tested in SUMO's traffic; from_sumo,
# trained in the sumo world and tested on the fast core. The train runs are the paper_table's
# and the claims sweep's sumo world's, found by their train config hash (a store without them
# trains them here first); the report pairs each transfer test with those sweeps' test of the
# same train run in its own traffic.
#   python -m pipelines.train --multirun experiment=transfer
experiment_name: transfer
hydra:
  sweeper:
    params:
      transfer: to_sumo,from_sumo
      method: dqn,rule_dqn
      seed: 0,1,2,3,4
