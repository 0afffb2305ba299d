# @package _global_
# The claims in the published code's world with its learner (world=original_code): 3 seeds, not
# 5, because the code's learner (16 single-transition updates per decision through the Keras
# network) costs several times a paper-learner run (make bench).
#   python -m pipelines.train --multirun experiment=claims_code
experiment_name: claims_code
hydra:
  sweeper:
    params:
      world: original_code
      method: dqn,rule_dqn,rules_only
      seed: 0,1,2
