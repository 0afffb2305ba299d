# @package _global_
# A hyperparameter search by Optuna (hydra_plugins/lcbench_optuna), for experiment=hpo_dqn.
defaults:
  - override /hydra/sweeper: lcbench_optuna
