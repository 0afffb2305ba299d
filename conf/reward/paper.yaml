# @package env
# Reward variant paper (coefficients in lcbench/env/reward.py); reward_overrides: any coefficient.
reward: paper
reward_overrides: {}
