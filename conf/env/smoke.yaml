# Tiny lap for CI and tests: same road and traffic, 300 m.
lap_length_m: 300.0
