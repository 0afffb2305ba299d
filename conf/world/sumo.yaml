# @package _global_
# Today's task with SUMO's traffic (Krauss car following, LC2013 lane changing): env=sumo.
defaults:
  - override /env: sumo
world_name: sumo
