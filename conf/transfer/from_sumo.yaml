# @package _global_
# A transfer test (experiment=transfer): policies trained in the sumo world (SUMO's traffic)
# tested in highway-env's IDM/MOBIL traffic on the fast core.
defaults:
  - override /world: sumo
test:
  traffic_core: fast
