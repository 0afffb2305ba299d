# Lighter traffic than the default 10 vehicles per km per lane.
traffic_density: 5.0
