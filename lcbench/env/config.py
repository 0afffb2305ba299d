"""The environment's configuration: defaults and the checks that run before any simulation."""

from __future__ import annotations

import copy

from lcbench.env.reward import reward_params


class ConfigError(ValueError):
    """A bad environment config; the message is one line naming the key."""


TRAFFIC_CORES = ("fast", "highway_env")

DEFAULTS: dict = {
    "lanes_count": 3,
    "lane_width": 4.0,
    "lap_length_m": 6946.0,
    "simulation_frequency": 15,
    "decision_min_interval_s": 1.0,
    "settle_offset_m": 0.3,
    "max_decision_period_s": 10.0,
    "traffic_density": 10.0,
    "traffic_window_m": [-150.0, 350.0],
    "traffic_speed_range": [13.0, 21.0],
    "traffic_core": "fast",
    "ego_initial_speed": 5.0,
    "ego_target_speed_mph": 49.5,
    "speed_limit_mph": 50.0,
    "ego_acceleration": 5.0,
    "ego_follow_distance_m": 20.0,
    "reward": "paper",
    "reward_overrides": {},
    "rules": {"enabled": False, "horizon_steps": 100, "step_s": 0.02, "threshold_m": 8.0},
    "collision_terminates": False,
    "chain_window_s": 5.0,
    "chain_zone_m": [-100.0, 20.0],
}

RULE_KEYS = ("enabled", "horizon_steps", "step_s", "threshold_m")


def _fail(key: str, problem: str) -> None:
    raise ConfigError(f"env config '{key}': {problem}")


def _pair(config: dict, key: str) -> tuple[float, float]:
    value = config[key]
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        _fail(key, f"expected two numbers [low, high], got {value!r}")
    if not low < high:
        _fail(key, f"expected low < high, got {value!r}")
    return low, high


def _positive(config: dict, key: str, allow_zero: bool = False) -> None:
    value = config[key]
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        _fail(key, f"expected a number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        _fail(key, f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")


def validate(config: dict) -> dict:
    """Check every key this environment reads; raise ConfigError with one clear line."""
    unknown = sorted(set(config) - set(DEFAULTS) - _HIGHWAY_ENV_KEYS)
    if unknown:
        _fail(unknown[0], f"unknown key; allowed: {', '.join(sorted(DEFAULTS))}")
    if config["lanes_count"] != 3:
        _fail(
            "lanes_count",
            f"only 3 lanes are supported (the paper's road), got {config['lanes_count']!r}",
        )
    for key in (
        "lane_width",
        "lap_length_m",
        "simulation_frequency",
        "decision_min_interval_s",
        "settle_offset_m",
        "max_decision_period_s",
        "ego_target_speed_mph",
        "speed_limit_mph",
        "ego_acceleration",
    ):
        _positive(config, key)
    for key in ("traffic_density", "ego_initial_speed", "ego_follow_distance_m", "chain_window_s"):
        _positive(config, key, allow_zero=True)
    if config["ego_target_speed_mph"] > config["speed_limit_mph"]:
        _fail("ego_target_speed_mph", "must not exceed speed_limit_mph")
    if config["ego_acceleration"] > 10.0:
        _fail("ego_acceleration", "must be at most 10 m/s^2 (the simulator's comfort limit)")
    low, high = _pair(config, "traffic_window_m")
    if not low < 0 < high:
        _fail("traffic_window_m", f"must hold the ego (low < 0 < high), got {[low, high]}")
    speed_low, _ = _pair(config, "traffic_speed_range")
    if speed_low <= 0:
        _fail("traffic_speed_range", "speeds must be > 0 m/s")
    _pair(config, "chain_zone_m")
    if config["traffic_core"] not in TRAFFIC_CORES:
        _fail(
            "traffic_core",
            f"unknown core {config['traffic_core']!r}; allowed: {', '.join(TRAFFIC_CORES)}",
        )
    try:
        reward_params(config["reward"], config["reward_overrides"])
    except ValueError as error:
        raise ConfigError(f"env config {error}") from None
    rules = config["rules"]
    if not isinstance(rules, dict):
        _fail("rules", f"expected a mapping with keys {', '.join(RULE_KEYS)}, got {rules!r}")
    unknown_rules = sorted(set(rules) - set(RULE_KEYS))
    if unknown_rules:
        _fail(f"rules.{unknown_rules[0]}", f"unknown key; allowed: {', '.join(RULE_KEYS)}")
    return config


_HIGHWAY_ENV_KEYS = {
    "observation",
    "action",
    "policy_frequency",
    "other_vehicles_type",
    "screen_width",
    "screen_height",
    "centering_position",
    "scaling",
    "show_trajectories",
    "render_agent",
    "offscreen_rendering",
    "manual_control",
    "real_time_rendering",
    "neighbour_vehicles_connected_lanes",
}


def merged(base: dict, update: dict | None) -> dict:
    """base updated with update, nested dicts (rules) merged rather than replaced."""
    result = copy.deepcopy(base)
    for key, value in (update or {}).items():
        if isinstance(value, dict) and isinstance(result.get(key), dict) and key == "rules":
            result[key] = {**result[key], **value}
        else:
            result[key] = copy.deepcopy(value)
    return result
