# Heavier traffic than the default (vehicles per km per lane).
defaults:
  - udacity
traffic_density: 30.0
