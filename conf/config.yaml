# lcbench: one run = env x reward x rules x agent x method x seed (docs/contracts.md).
# Every key and its default is in lcbench/config.py (the schema `lcbench_schema`); this file and
# the group options only say what differs from there. Reward options come from the reward
# variants themselves (pipelines/schema.py).
defaults:
  - lcbench_schema
  - reward: paper           # before env, so that an env preset can override it
  - env: udacity
  - rules: "off"
  - agent: dqn_paper
  - method: dqn
  - world: default          # a named set of env/agent options (conf/world/), after env and agent
  - transfer: null          # transfer=to_sumo|from_sumo: trained in one world, tested in another core
  - _self_
  - sweep: grouped          # hydra/sweeper=lcbench; an experiment may choose sweep=optuna
  - experiment: null        # experiment=paper_table|reward_ablation|smoke (sweeps, --multirun)
  - override hydra/launcher: joblib

hydra:
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [tracking.uri, progress, experiment]   # keep sweep subdir names short
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  callbacks:
    prepare_tracking:
      _target_: pipelines._common.PrepareTracking
