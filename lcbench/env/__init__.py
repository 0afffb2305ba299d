"""The lane-change environment on highway-env."""

from lcbench.env.config import ConfigError
from lcbench.env.lane_change_env import KEEP, LEFT, RIGHT, LaneChangeEnv

ENV_ID = "lcbench/LaneChange-v0"

__all__ = ["ENV_ID", "KEEP", "LEFT", "RIGHT", "ConfigError", "LaneChangeEnv"]
