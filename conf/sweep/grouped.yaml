# @package _global_
# The default sweeper: the basic sweeper with the seeds of a configuration grouped into jobs
# (hydra_plugins/lcbench_sweeper). A group of its own, so that an experiment can choose another
# sweeper (`override /sweep: optuna`): Hydra keeps the first override of hydra/sweeper it meets,
# which would be the primary config's.
defaults:
  - override /hydra/sweeper: lcbench
