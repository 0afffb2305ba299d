# @package env.rules
# The rule filter (PAPER.md): 2 s horizon of 100 points, cancel a change closer than 8 m.
enabled: true
horizon_steps: 100
step_s: 0.02
threshold_m: 8.0
