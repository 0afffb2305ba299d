# @package _global_
# Today's world: every env and agent key at its default (the paper_table's runs).
world_name: default
