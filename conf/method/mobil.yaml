# @package _global_
# No learning: highway-env's MOBIL criterion decides the ego's lane changes.
defaults:
  - override /rules: "off"
method:
  name: mobil
