"""lcbench: the lane-change DQN study of Wang et al. (2019), reproducible on highway-env."""

import gymnasium as gym

from lcbench.env import ENV_ID

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="lcbench.env:LaneChangeEnv")

__version__ = "0.1.0"
