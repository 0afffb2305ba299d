"""The lane-change environment on highway-env."""

from lcbench.env.config import EnvConfig, RulesConfig
from lcbench.env.lane_change_env import KEEP, LEFT, RIGHT, LaneChangeEnv
from lcbench.errors import ConfigError

ENV_ID = "lcbench/LaneChange-v0"

__all__ = [
    "ENV_ID",
    "KEEP",
    "LEFT",
    "RIGHT",
    "ConfigError",
    "EnvConfig",
    "LaneChangeEnv",
    "RulesConfig",
]
