# @package _global_
# From today's default, each of the published code's options alone (conf/world/), dqn and
# rule_dqn, 3 seeds: what each one moves. The default world's seeds 0-2 are the paper_table's.
#   python -m pipelines.train --multirun experiment=one_at_a_time
experiment_name: one_at_a_time
hydra:
  sweeper:
    params:
      world: code_speed_rule,no_yield,struck_stay,box_collisions,gap_rule,code_collision_penalty,charge_vetoed,code_updates,staged_epsilon,keras_network
      method: dqn,rule_dqn
      seed: 0,1,2
