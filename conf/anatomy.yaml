# The collision anatomy (python -m pipelines.anatomy). Every key and its default:
# AnatomyConfig in lcbench/anatomy.py. Override on the command line, e.g.
#   python -m pipelines.anatomy experiments=[claims] worlds=[no_yield] out_dir=/tmp/anatomy
defaults:
  - anatomy_schema
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: .
  output_subdir: null
