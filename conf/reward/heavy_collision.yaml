# @package env
# Reward variant heavy_collision (coefficients in lcbench/env/reward.py); reward_overrides: any coefficient.
reward: heavy_collision
reward_overrides: {}
