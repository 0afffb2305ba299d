# @package _global_
# Every reward variant with the rule filter off (dqn) and on (rule_dqn), 3 seeds.
#   python -m pipelines.train --multirun experiment=reward_ablation
experiment_name: reward_ablation
hydra:
  sweeper:
    params:
      reward: paper,original_code,chain_collision,no_lane_change_cost,speed_only,heavy_collision
      method: dqn,rule_dqn
      seed: 0,1,2
