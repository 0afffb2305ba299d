# lcbench: one run = env x reward x rules x agent x method x seed. See DESIGN.md.
defaults:
  - lcbench_schema          # structured config (pipelines/schema.py): typos fail early
  - env: udacity
  - reward: paper
  - rules: "off"
  - agent: dqn_paper
  - method: dqn
  - _self_
  - experiment: null        # experiment=paper_table|reward_ablation|smoke (sweeps, --multirun)
  - override hydra/launcher: joblib

seed: 0
threads: 1                  # torch threads per run; a sweep runs one job per core
progress: true
experiment_name: adhoc

train:
  episodes: 100
  checkpoint_every: 5       # episodes; metrics are logged once their checkpoint is stored
  test_after: true          # the train pipeline runs the test stage right after training

test:
  episodes: 10
  video: false
  train_run_id: null

tracking:
  uri: null                 # null: $MLFLOW_TRACKING_URI, else sqlite:///<project>/mlflow.db
  experiment: lcbench
  skip_finished: true       # a finished run with the same config hash is not run again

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
