"""lcbench's Optuna sweeper plugin (`hydra/sweeper=lcbench_optuna`): see `optuna_sweeper`."""
