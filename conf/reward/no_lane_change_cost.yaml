# @package env
# Reward variant no_lane_change_cost (coefficients in lcbench/env/reward.py); reward_overrides: any coefficient.
reward: no_lane_change_cost
reward_overrides: {}
