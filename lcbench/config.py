"""Typed configuration of a run: plain dataclasses, no Hydra.

The pipelines register these as Hydra structured configs, so a typo or a value of the wrong type
fails at composition; `validate` adds the checks a type cannot express (positive counts, known
names) so that every bad input is reported in one line before any simulation starts.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

from lcbench.env.config import DEFAULTS as ENV_DEFAULTS
from lcbench.env.config import merged
from lcbench.env.config import validate as validate_env
from lcbench.env.reward import REWARD_VARIANTS

METHODS = ("dqn", "rule_dqn", "rules_only", "keep_lane", "mobil")
LEARNING_METHODS = ("dqn", "rule_dqn")
REWARDS = tuple(REWARD_VARIANTS)
EPSILON_SCHEDULES = ("report", "staged")


class ConfigError(ValueError):
    """A bad configuration value; its message is one line naming the key."""


def _env_default(key: str):
    """The environment's own default, so this schema and lcbench.env never disagree."""
    return field(default_factory=lambda: copy.deepcopy(ENV_DEFAULTS[key]))


@dataclass
class RulesConfig:
    enabled: bool = ENV_DEFAULTS["rules"]["enabled"]
    horizon_steps: int = ENV_DEFAULTS["rules"]["horizon_steps"]
    step_s: float = ENV_DEFAULTS["rules"]["step_s"]
    threshold_m: float = ENV_DEFAULTS["rules"]["threshold_m"]


@dataclass
class EnvConfig:
    """The environment's config keys, named exactly as in docs/contracts.md."""

    lanes_count: int = _env_default("lanes_count")
    lane_width: float = _env_default("lane_width")
    lap_length_m: float = _env_default("lap_length_m")
    simulation_frequency: int = _env_default("simulation_frequency")
    decision_min_interval_s: float = _env_default("decision_min_interval_s")
    settle_offset_m: float = _env_default("settle_offset_m")
    max_decision_period_s: float = _env_default("max_decision_period_s")
    traffic_density: float = _env_default("traffic_density")
    traffic_window_m: list[float] = _env_default("traffic_window_m")
    traffic_speed_range: list[float] = _env_default("traffic_speed_range")
    traffic_core: str = _env_default("traffic_core")
    ego_initial_speed: float = _env_default("ego_initial_speed")
    ego_target_speed_mph: float = _env_default("ego_target_speed_mph")
    speed_limit_mph: float = _env_default("speed_limit_mph")
    ego_acceleration: float = _env_default("ego_acceleration")
    ego_follow_distance_m: float = _env_default("ego_follow_distance_m")
    reward: str = _env_default("reward")
    reward_overrides: dict[str, Any] = _env_default("reward_overrides")  # numbers and flags
    rules: RulesConfig = field(default_factory=RulesConfig)
    collision_terminates: bool = _env_default("collision_terminates")
    chain_window_s: float = _env_default("chain_window_s")
    chain_zone_m: list[float] = _env_default("chain_zone_m")


@dataclass
class EpsilonConfig:
    """`report`: start x decay**updates, floored; `staged`: the code's floors by episode."""

    schedule: str = "report"
    start: float = 1.0
    decay: float = 0.99985
    floor: float = 0.03
    staged_floors: list[list[float]] = field(default_factory=lambda: [[40.0, 0.3], [70.0, 0.1]])


@dataclass
class AgentConfig:
    lr: float = 0.00025
    gamma: float = 0.9
    batch_size: int = 16
    two_memories: bool = True
    memory_size: int = 20000
    target_update_every: int = 10
    epsilon: EpsilonConfig = field(default_factory=EpsilonConfig)


@dataclass
class MethodConfig:
    name: str = "dqn"


@dataclass
class TrainConfig:
    episodes: int = 100
    checkpoint_every: int = 5
    test_after: bool = True


@dataclass
class TestConfig:
    episodes: int = 10
    video: bool = False
    train_run_id: str | None = None  # evaluate this train run instead of the one found by hash


@dataclass
class TrackingConfig:
    uri: str | None = None
    experiment: str = "lcbench"
    skip_finished: bool = True


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    method: MethodConfig = field(default_factory=MethodConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    test: TestConfig = field(default_factory=TestConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    seed: int = 0
    threads: int = 1
    progress: bool = True
    experiment_name: str = "adhoc"


def env_kwargs(env: dict[str, Any]) -> dict[str, Any]:
    """The dict handed to `gym.make(..., config=...)` (a copy, safe to mutate)."""
    return copy.deepcopy(dict(env))


def validate(cfg: dict[str, Any]) -> None:
    """Raise ConfigError (one line) for values a type annotation cannot rule out."""

    def need(ok: bool, key: str, why: str) -> None:
        if not ok:
            raise ConfigError(f"{key}={_get(cfg, key)!r}: {why}")

    need(cfg["method"]["name"] in METHODS, "method.name", f"unknown method, expected {METHODS}")
    need(cfg["env"]["reward"] in REWARDS, "env.reward", f"unknown reward, expected {REWARDS}")
    need(cfg["train"]["episodes"] > 0, "train.episodes", "must be positive")
    need(cfg["train"]["checkpoint_every"] > 0, "train.checkpoint_every", "must be positive")
    need(cfg["test"]["episodes"] > 0, "test.episodes", "must be positive")
    need(cfg["env"]["lap_length_m"] > 0, "env.lap_length_m", "must be positive")
    need(cfg["threads"] > 0, "threads", "must be positive")
    agent = cfg["agent"]
    need(agent["lr"] > 0, "agent.lr", "must be positive")
    need(0 <= agent["gamma"] < 1, "agent.gamma", "must be in [0, 1)")
    need(agent["batch_size"] > 0, "agent.batch_size", "must be positive")
    need(
        not agent["two_memories"] or agent["batch_size"] % 2 == 0,
        "agent.batch_size",
        "must be even with two memories (half from each)",
    )
    need(agent["memory_size"] >= agent["batch_size"], "agent.memory_size", "smaller than a batch")
    need(agent["target_update_every"] > 0, "agent.target_update_every", "must be positive")
    eps = agent["epsilon"]
    need(
        eps["schedule"] in EPSILON_SCHEDULES,
        "agent.epsilon.schedule",
        f"expected one of {EPSILON_SCHEDULES}",
    )
    need(0 < eps["decay"] <= 1, "agent.epsilon.decay", "must be in (0, 1]")
    need(0 <= eps["floor"] <= eps["start"] <= 1, "agent.epsilon.floor", "need 0<=floor<=start<=1")
    try:
        validate_env(merged(ENV_DEFAULTS, cfg["env"]))
    except ValueError as exc:
        message = str(exc)
        raise ConfigError(message if message.startswith("env") else f"env.{message}") from None


def _get(cfg: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        cfg = cfg[part]
    return cfg
