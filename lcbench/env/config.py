"""The environment's configuration: every key, its default and the values it takes, in one place.

`EnvConfig` is what `LaneChangeEnv` reads (`env.params`); `LaneChangeEnv.default_config()`, the
Hydra schema of a run and docs/contracts.md all come from it. `check_env_config` is the one check
of these values, run before anything is simulated; each refusal is a one-line `ConfigError`
naming the key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from lcbench.checks import check_fields, choice, fail, number, pair
from lcbench.env.reward import REWARD_VARIANTS, reward_params
from lcbench.errors import ConfigError

TRAFFIC_CORES = ("fast", "highway_env", "sumo")
SUMO_CAR_FOLLOW_MODELS = ("Krauss", "IDM")
SUMO_LANE_CHANGE_MODELS = ("LC2013", "SL2015")
RULE_CHECKS = ("trajectory", "gap", "both")
EGO_SPEED_RULES = ("lcbench", "original_code")
COLLISION_SHAPES = ("polygon", "box")
CORE_OPTIONS = {
    "traffic_sees_ego": ("fast",),
    "collision_shape": ("fast",),
}
"""The world options that only some traffic cores implement (the others refuse them)."""
MIN_SPAWN_GAP_M = 12.0
"""No two traffic cars are placed closer than this in one lane (bounds the density)."""


@dataclass
class RulesConfig:
    """The rule filter (docs/paper.md): predict 2 s ahead, cancel a change closer than 8 m."""

    enabled: bool = False
    horizon_steps: int = number(100, 1, 10_000, doc="points of the prediction")
    step_s: float = number(0.02, 0.0, 1.0, open_low=True, doc="s between points")
    threshold_m: float = number(8.0, 0.0, 100.0, doc="closest allowed distance, m")
    # trajectory: the paper's prediction; gap: the published code's commented-out rule (no car
    # of the target lane within gap_ahead_m ahead and gap_behind_m behind); both: either vetoes
    check: str = choice("trajectory", RULE_CHECKS)
    gap_ahead_m: float = number(25.0, 0.0, 500.0, doc="gap rule, m ahead (centre to centre)")
    gap_behind_m: float = number(30.0, 0.0, 500.0, doc="gap rule, m behind")


@dataclass
class EnvConfig:
    """The environment's keys, named exactly as in docs/contracts.md."""

    lanes_count: int = number(3, 3, 3, doc="the paper's road")
    lane_width: float = number(4.0, 2.0, 6.0, doc="m")
    lap_length_m: float = number(6946.0, 0.0, 100_000.0, open_low=True, doc="one episode, m")
    # a lap also ends (truncated) after this much simulated time; 0: never. Where wrecks stay,
    # an ego that keeps its lane behind one would otherwise never finish its lap.
    episode_time_limit_s: float = number(0.0, 0.0, 86_400.0, doc="simulated s; 0: none")
    simulation_frequency: int = number(15, 1, 100, doc="Hz")
    decision_min_interval_s: float = number(1.0, 0.0, 60.0, open_low=True, doc="s")
    settle_offset_m: float = number(0.3, 0.0, 2.0, open_low=True, doc="settled within, m")
    max_decision_period_s: float = number(10.0, 0.0, 600.0, open_low=True, doc="s")
    traffic_density: float = number(10.0, 0.0, 80.0, doc="vehicles per km per lane")
    traffic_window_m: list[float] = pair([-150.0, 350.0], -2000.0, 2000.0, doc="around the ego")
    traffic_speed_range: list[float] = pair([13.0, 21.0], 0.0, 60.0, doc="desired, m/s")
    traffic_core: str = choice("fast", TRAFFIC_CORES)
    ego_initial_speed: float = number(5.0, 0.0, 60.0, doc="m/s")
    ego_target_speed_mph: float = number(49.5, 0.0, 200.0, open_low=True)
    speed_limit_mph: float = number(50.0, 0.0, 200.0, open_low=True)
    ego_acceleration: float = number(5.0, 0.0, 10.0, open_low=True, doc="m/s^2")
    ego_follow_distance_m: float = number(20.0, 0.0, 200.0, doc="m, see ego_speed_rule")
    # lcbench: brake behind a slower car (or any car under half the distance) in the ego's or
    # its target lane, bumper to bumper; original_code: the published code's, target lane only,
    # centre to centre, now or at the end of the planned path, hold behind a faster car, acting
    # ego_actuation_lag_s later (lcbench/env/ego.py)
    ego_speed_rule: str = choice("lcbench", EGO_SPEED_RULES)
    ego_actuation_lag_s: float = number(1.0, 0.0, 5.0, doc="original_code rule: planned path, s")
    reward: str = choice("paper", tuple(REWARD_VARIANTS))
    reward_overrides: dict[str, Any] = field(default_factory=dict)
    rules: RulesConfig = field(default_factory=RulesConfig)
    collision_terminates: bool = False
    # the published code's world (CORE_OPTIONS: the cores that have each): traffic that does
    # not yield to the ego; a struck car stays on the road and brakes to a stop until it leaves
    # the window; the code's collision box (|dx| < 5.5 m, |dy| < 2.5 m) for the ego's contacts
    traffic_sees_ego: bool = True
    struck_cars_stay: bool = False
    collision_shape: str = choice("polygon", COLLISION_SHAPES)
    chain_window_s: float = number(5.0, 0.0, 600.0, doc="s after an ego lane change")
    chain_zone_m: list[float] = pair([-100.0, 20.0], -2000.0, 2000.0, doc="x - ego x, m")
    # The SUMO core's own keys (`traffic_core: sumo`, lcbench/env/sumo_traffic.py); the other
    # cores ignore them.
    sumo_car_follow_model: str = choice("Krauss", SUMO_CAR_FOLLOW_MODELS)
    sumo_lane_change_model: str = choice("LC2013", SUMO_LANE_CHANGE_MODELS)
    sumo_lane_change_duration_s: float = number(1.5, 0.0, 10.0, doc="LC2013: 0 is instant")
    sumo_lateral_resolution_m: float = number(0.8, 0.0, 4.0, open_low=True, doc="SL2015, m")
    sumo_sigma: float = number(0.5, 0.0, 1.0, doc="driver imperfection")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> EnvConfig:
        """The defaults updated by `values` (`rules` may be partial); unknown keys refused."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown key; allowed: {', '.join(sorted(known))}")
        values = dict(values)
        rules = values.pop("rules", None)
        if rules is not None and not isinstance(rules, (dict, RulesConfig)):
            fail("rules", rules, "expected a mapping of the rule filter's keys")
        if isinstance(rules, dict):
            allowed = {f.name for f in dataclasses.fields(RulesConfig)}
            bad = sorted(set(rules) - allowed)
            if bad:
                raise ConfigError(f"rules.{bad[0]}: unknown key; allowed: {', '.join(allowed)}")
            rules = RulesConfig(**rules)
        return cls(**values, rules=rules or RulesConfig())

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


FILTER_ONLY_KEYS = (
    *(f"rules.{f.name}" for f in dataclasses.fields(RulesConfig) if f.name != "enabled"),
    "reward_overrides.charge_vetoed_requests",
)
"""The keys that act only through the rule filter: its own settings and the charge for a
request it vetoes. With the filter off nothing is vetoed, so they cannot change a lap."""


def acting_values(env: dict[str, Any]) -> dict[str, Any]:
    """`env` (an `EnvConfig.as_dict()`) as it acts: with the rule filter off, every
    FILTER_ONLY_KEYS value at its default (an override dropped), so that a config differing
    from another only there is, by its hash, the same run."""
    if env["rules"]["enabled"]:
        return env
    out = {**env, "rules": dict(env["rules"]), "reward_overrides": dict(env["reward_overrides"])}
    defaults = RulesConfig()
    for key in FILTER_ONLY_KEYS:
        group, name = key.split(".")
        if group == "rules":
            out["rules"][name] = getattr(defaults, name)
        else:
            out[group].pop(name, None)
    return out


def vehicles_count(cfg: EnvConfig) -> int:
    """Traffic cars kept in the window: density x lanes x window length."""
    low, high = cfg.traffic_window_m
    return int(round(cfg.traffic_density * cfg.lanes_count * (high - low) / 1000))


def check_env_config(cfg: EnvConfig, prefix: str = "") -> EnvConfig:
    """Refuse, in one line naming the key, any value the environment cannot run with."""
    check_fields(cfg, prefix)
    low, high = cfg.traffic_window_m
    if not low < 0 < high:
        fail(
            f"{prefix}traffic_window_m", cfg.traffic_window_m, "must hold the ego (low < 0 < high)"
        )
    if cfg.traffic_speed_range[0] <= 0:
        fail(f"{prefix}traffic_speed_range", cfg.traffic_speed_range, "speeds must be > 0 m/s")
    room = cfg.lanes_count * int((high - low) // MIN_SPAWN_GAP_M)
    if vehicles_count(cfg) > room:
        fail(
            f"{prefix}traffic_density",
            cfg.traffic_density,
            f"{vehicles_count(cfg)} vehicles do not fit in the window ({room} at most)",
        )
    if cfg.ego_target_speed_mph > cfg.speed_limit_mph:
        fail(f"{prefix}ego_target_speed_mph", cfg.ego_target_speed_mph, "exceeds speed_limit_mph")
    defaults = EnvConfig()
    for key, cores in CORE_OPTIONS.items():
        if getattr(cfg, key) != getattr(defaults, key) and cfg.traffic_core not in cores:
            where = " or ".join(f"traffic_core={core}" for core in cores)
            fail(f"{prefix}{key}", getattr(cfg, key), f"supported by {where} only")
    if cfg.max_decision_period_s < cfg.decision_min_interval_s:
        fail(
            f"{prefix}max_decision_period_s",
            cfg.max_decision_period_s,
            "must be >= decision_min_interval_s",
        )
    try:
        reward_params(cfg.reward, cfg.reward_overrides)
    except ValueError as error:
        raise ConfigError(f"{prefix}{error}") from None
    return cfg
