# The report stage (python -m pipelines.report). Every key and its default: ReportConfig in
# lcbench/report/build.py. Override on the command line, e.g.
#   python -m pipelines.report experiment_name=smoke out_dir=/tmp/report gif.enabled=false
defaults:
  - report_schema
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: .
  output_subdir: null
