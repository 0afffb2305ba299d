# `python -m pipelines.archive` (make results, and the first step of make reproduce): finished
# runs to files under results/runs and back. Keys and defaults: ArchiveConfig in
# lcbench/tracking/archive.py, e.g.
#   python -m pipelines.archive action=import tracking_uri=sqlite:////tmp/fresh.db
defaults:
  - archive_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
