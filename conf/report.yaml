# The report stage (python -m pipelines.report). Schema: lcbench.report.build.ReportConfig,
# so a misspelt key fails with one line before MLflow is touched.
# Override on the command line, e.g. `python -m pipelines.report experiment_name=smoke
# out_dir=/tmp/report gif.enabled=false`.
defaults:
  - report_schema
  - _self_
  - override hydra/job_logging: stdout

tracking_uri: null            # null: MLFLOW_TRACKING_URI, else sqlite:///<repo>/mlflow.db
experiment_name: null         # shorthand: experiment_name=smoke sets both experiments below
mlflow_experiments: null      # MLflow experiment names to read; null: all of them
paper_experiment: paper_table # lcbench.experiment tag of the paper table's runs
paper_reward: paper
ablation_experiment: reward_ablation
ablation_fill_from: [paper_table]  # same-config runs a sweep skipped (see build.ablation_stats)
ablation_methods: [dqn, rule_dqn]
train_episodes_in_figure: 10
bootstrap:
  confidence: 0.95
  n_resamples: 10000
  seed: 0
gif:
  enabled: true
  seconds: 30
  method: rule_dqn
  fps: 15                    # frames per simulated second; 15 (= the simulation rate) plays in real time
log_to_mlflow: true
report_mlflow_experiment: lcbench

hydra:
  run:
    dir: .
  output_subdir: null
