# @package env
# Reward variant chain_collision (coefficients in lcbench/env/reward.py); reward_overrides: any coefficient.
reward: chain_collision
reward_overrides: {}
