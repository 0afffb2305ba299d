# @package _global_
# A transfer test (experiment=transfer): policies trained in the default world (highway-env's
# IDM/MOBIL traffic on the fast core) tested in SUMO's traffic.
defaults:
  - override /world: default
test:
  traffic_core: sumo
