# @package _global_
# Transfer between simulators: dqn and rule_dqn trained in one traffic model, tested (10 laps a
# seed) in the other, 5 seeds. Trained in the default world (highway-env's IDM/MOBIL traffic on
# the fast core) and tested in SUMO's traffic, and trained in the sumo world and tested on the
# fast core. The train runs are the paper_table's and the claims sweep's sumo world (found by
# their train config hash, not trained again; a store without them trains them here). The
# points whose test core is the training core are those sweeps' own test runs (test.traffic_core
# set to the training core hashes as unset), found and skipped: the report pairs each transfer
# test with the test of the same train run in its own traffic.
#   python -m pipelines.train --multirun experiment=transfer
experiment_name: transfer
hydra:
  sweeper:
    params:
      world: default,sumo
      test.traffic_core: fast,sumo
      method: dqn,rule_dqn
      seed: 0,1,2,3,4
