# @package _global_
# Does the bfloat16 speed mode learn as well as float32? DQN and rule-based DQN, the paper
# table's 5 seeds with agent.precision=bfloat16; the float32 side is the paper table's runs.
#   python -m pipelines.train --multirun experiment=precision
experiment_name: precision
hydra:
  sweeper:
    params:
      world: bfloat16
      method: dqn,rule_dqn
      seed: 0,1,2,3,4
