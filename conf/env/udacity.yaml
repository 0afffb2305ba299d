# docs/paper.md's task: one 6946 m lap of a 3-lane, 50 MPH highway, the default traffic. Every key
# keeps its default (lcbench/env/config.py, EnvConfig).
