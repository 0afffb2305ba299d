# `python -m pipelines.reproduce` (what `make reproduce` runs): every experiment as a Hydra
# multirun on the local cores, then the report. Finished runs are found in MLflow and skipped,
# so running it again only does what is missing; an interrupted run resumes from its checkpoint.
# Keys and defaults: ReproduceConfig in pipelines/schema.py, e.g.
#   python -m pipelines.reproduce experiments=[paper_table] jobs=2
defaults:
  - reproduce_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
