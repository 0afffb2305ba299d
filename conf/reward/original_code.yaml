# @package env
# Reward variant original_code (coefficients in lcbench/env/reward.py); reward_overrides: any coefficient.
reward: original_code
reward_overrides: {}
