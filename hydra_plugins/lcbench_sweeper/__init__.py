"""lcbench's Hydra sweeper plugin (`hydra/sweeper=lcbench`): see `grouped_sweeper`."""
