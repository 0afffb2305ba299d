# @package env.rules
enabled: false
horizon_steps: 100
step_s: 0.02
threshold_m: 8.0
