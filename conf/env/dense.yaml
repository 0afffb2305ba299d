# Heavier traffic than the default 10 vehicles per km per lane.
traffic_density: 30.0
