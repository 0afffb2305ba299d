# @package _global_
# The paper's claims in several worlds (conf/world/): dqn, rule_dqn and rules_only, and the
# baselines keep_lane and mobil (no learning, minutes), 5 seeds, 100 training and 10 test laps.
# The default world's runs are the paper_table's (found by their config hash, not run again).
# The full published-code world is claims_code (3 seeds).
#   python -m pipelines.train --multirun experiment=claims
experiment_name: claims
hydra:
  sweeper:
    params:
      world: default,calibrated,no_yield,struck_stay,sumo
      method: dqn,rule_dqn,rules_only,keep_lane,mobil
      seed: 0,1,2,3,4
