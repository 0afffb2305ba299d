# @package _global_
# Hyperparameter search (issue 14): Optuna's TPE over the learning rate, discount, target copy
# interval and batch size, one study per method (DQN and rule-based DQN), 20 trials each. A
# trial trains and tests the validation seeds 100 and 101 (the paper_table's seeds are 0-4, so
# its training and test laps are never those of the search) and scores the mean of their
# test/mean_return. The study is kept in optuna.db beside the MLflow store: the same command
# again continues it (hydra_plugins/lcbench_optuna).
#   python -m pipelines.train --multirun experiment=hpo_dqn
defaults:
  - override /sweep: optuna
experiment_name: hpo_dqn
seed: 100
seeds: [100, 101]
hydra:
  sweeper:
    n_trials: 20
    n_jobs: 2
    grid:
      method: dqn,rule_dqn
    params:
      agent.lr: tag(log, interval(0.00001, 0.003))
      agent.gamma: interval(0.8, 0.99)
      agent.target_update_every: tag(log, int(interval(1, 500)))
      agent.batch_size: choice(16, 32, 64)
