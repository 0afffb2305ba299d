# @package env
# Reward variant speed_only (coefficients in lcbench/env/reward.py); reward_overrides: any coefficient.
reward: speed_only
reward_overrides: {}
