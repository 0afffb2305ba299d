# `python -m pipelines.reproduce` (what `make reproduce` runs): every experiment as a Hydra
# multirun on the local cores, then the report. Finished runs are found in MLflow and skipped,
# so running it again only does what is missing; an interrupted run resumes from its checkpoint.
#   python -m pipelines.reproduce experiments=[paper_table] jobs=2
defaults:
  - reproduce_schema
  - _self_

experiments: [paper_table, reward_ablation]
jobs: -1                     # parallel training jobs (joblib); -1: one per core
launcher: joblib             # any conf/hydra/launcher option, e.g. submitit_slurm
train_overrides: []          # extra overrides for every sweep point, e.g. [train.episodes=20]
report: true
report_overrides: []         # e.g. [out_dir=/tmp/report, gif.enabled=false]
timing_file: null            # where to write the stage wall times (JSON); null: <report out_dir>/reproduce_timing.json

hydra:
  run:
    dir: .
  output_subdir: null
