# @package _global_
# docs/paper.md's table: every method, 5 seeds, 100 training and 10 test episodes.
#   python -m pipelines.train --multirun experiment=paper_table
experiment_name: paper_table
test:
  video: true              # the report shows rule_dqn's first test lap
hydra:
  sweeper:
    params:
      method: rules_only,dqn,rule_dqn,keep_lane,mobil
      seed: 0,1,2,3,4
