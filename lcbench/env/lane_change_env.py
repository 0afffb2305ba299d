"""`lcbench/LaneChange-v0`: one lap of a Udacity-like 3-lane highway, one lane decision at a time.

The agent only decides lanes; a rule-based speed controller drives the ego along, and each
decision is asked for once the ego is settled in a lane, at least a second after the last one.
Laid out as highway-env's environments are: `default_config`, `_reset` builds the scene, and
`step` wires small parts (`_act`, `_simulate`, `_rewards`, `_is_terminated`, `_is_truncated`,
`_info`). Traffic lives behind `TrafficCore`, the state is the paper's grid (`observation`), the
reward comes from `reward`, and the rule filter from `lcbench.safety`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork

from lcbench.env import observation as obs_grid
from lcbench.env.config import EnvConfig, check_env_config, vehicles_count
from lcbench.env.ego import MPH
from lcbench.env.reward import DecisionOutcome, reward_params, reward_terms
from lcbench.env.traffic import HighwayEnvTraffic, StepEvents, TrafficCore, TrafficParams
from lcbench.errors import ConfigError
from lcbench.safety import RuleFilter

KEEP, RIGHT, LEFT = 0, 1, 2
EGO_START_X = 200.0
ROAD_MARGIN_M = 200.0
EPISODE_TOTALS = (
    "lane_changes",  # executed
    "lane_change_requests",  # every decision other than keep, illegal and vetoed ones included
    "illegal_requests",  # left from the leftmost lane, right from the rightmost
    "code_lane_changes",  # what the published code counted: executed + illegal
    "collisions",
    "chain_collisions",
    "rule_vetoes",
    "decisions",
)
# highway-env's own keys this environment keeps in its config (rendering, mostly)
HIGHWAY_ENV_KEYS = frozenset(
    {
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
)


def traffic_core_class(name: str, params: EnvConfig | None = None) -> Callable[..., TrafficCore]:
    """The core `traffic_core: name` makes, called as core(road, traffic_params, rng); the SUMO
    core also reads its own keys from `params` (the defaults without)."""
    if name == "highway_env":
        return HighwayEnvTraffic
    if name == "sumo":
        from functools import partial

        from lcbench.env.sumo_traffic import SumoOptions, SumoTraffic

        return partial(SumoTraffic, options=SumoOptions.from_env(params or EnvConfig()))
    from lcbench.env.fast_traffic import FastTraffic

    return FastTraffic


def chain_collisions(
    collision_x: list[float],
    ego_x: float,
    since_change_s: float,
    zone: tuple[float, float],
    window_s: float,
) -> int:
    """Traffic collisions that count as set off by the ego: within `window_s` of its last
    executed lane change and at x - ego_x inside `zone` (both bounds included)."""
    if since_change_s > window_s:
        return 0
    return sum(zone[0] <= x - ego_x <= zone[1] for x in collision_x)


@dataclass(frozen=True)
class LaneRequest:
    """What a decision asked for and what became of it, before the period is simulated."""

    requested: bool
    target: int  # the lane the ego heads for (its own when nothing is executed)
    illegal: bool  # off the road: the ego stays
    invalid: bool  # no car ahead in the ego's lane: executed, and charged r_ch2
    vetoed: bool  # cancelled by the rule filter

    @property
    def executed(self) -> bool:
        return self.requested and not self.illegal and not self.vetoed


@dataclass
class _Period:
    """A decision period being driven."""

    target_y: float
    start_x: float
    min_steps: int
    max_steps: int
    steps: int = 0
    collisions: int = 0
    chain: int = 0


class PaperGrid:
    """highway-env's observation-type role for the paper's grid: `space()` and `observe()`.

    `observe` also keeps the encoding on the env (`env.observation`), which the invalid-change
    rule reads, and hands out copies, so wrappers that convert arrays in place cannot alter it.
    """

    def __init__(self, env: LaneChangeEnv) -> None:
        self.env = env

    def space(self) -> spaces.Dict:
        return obs_grid.observation_space(self.env.params.lanes_count)

    def observe(self) -> dict[str, np.ndarray]:
        env = self.env
        snap = env.traffic.snapshot()
        ego = env.vehicle
        env.observation = obs_grid.encode(
            ego.x,
            ego.band(),
            float(ego.speed) / MPH,
            snap.x,
            snap.lane,
            snap.speed / MPH,
            env.params.lanes_count,
        )
        first = obs_grid.first_rows(ego.x, snap.x)
        env.sensed = int(obs_grid.in_grid(first).sum())  # the cars in the grid
        return {key: value.copy() for key, value in env.observation.items()}


class LaneChangeEnv(AbstractEnv):
    """The lane-change decision task of Wang et al. (2019) on highway-env."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 15}

    def __init__(self, config: dict | None = None, render_mode: str | None = None):
        self.frame_callback: Callable[[], None] | None = None
        self._shared = None
        super().__init__(config, render_mode)

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        for key in ("observation", "action"):  # the paper's spaces are fixed, not configured
            config.pop(key)
        config.update(
            {"screen_width": 900, "screen_height": 180, "centering_position": [0.35, 0.5]}
        )
        config["scaling"] = 5.0
        config.update(EnvConfig().as_dict())
        return config

    def configure(self, config: dict | None) -> None:
        """Merge `config` (a partial `rules` mapping is merged too), then check it."""
        config = dict(config or {})
        rules = config.pop("rules", None)
        self.config.update(config)
        if rules is not None:
            self.config["rules"] = {**self.config["rules"], **dict(rules)}
        env_keys = {k: v for k, v in self.config.items() if k not in HIGHWAY_ENV_KEYS}
        try:
            self.params = check_env_config(EnvConfig.from_dict(env_keys))
        except ConfigError as error:
            raise ConfigError(f"env config {error}") from None
        super().configure(None)

    def define_spaces(self) -> None:
        self.observation_type = PaperGrid(self)
        self.action_type = None  # the ego is steered by `_act`, not by a highway-env action type
        self.observation_space = self.observation_type.space()
        self.action_space = spaces.Discrete(3)

    # ------------------------------------------------------------------ the scene
    def _reset(self) -> None:
        p = self.params
        self.dt = 1.0 / p.simulation_frequency
        self.reward_params = reward_params(p.reward, p.reward_overrides)
        self.rule_filter = RuleFilter(p.rules.horizon_steps, p.rules.step_s, p.rules.threshold_m)
        self.road = Road(
            network=self._road_network(p.speed_limit_mph * MPH),
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
        )
        traffic = TrafficParams(
            lanes_count=p.lanes_count,
            lane_width=p.lane_width,
            vehicles_count=vehicles_count(p),
            window=tuple(p.traffic_window_m),
            speed_range=tuple(p.traffic_speed_range),
            traffic_sees_ego=p.traffic_sees_ego,
            struck_cars_stay=p.struck_cars_stay,
            collision_shape=p.collision_shape,
        )
        traffic_rng = np.random.default_rng(self.np_random.integers(2**63))
        self.traffic = self._make_traffic(self.road, traffic, traffic_rng)
        lane_index = ("0", "1", p.lanes_count // 2)
        self.vehicle = self.traffic.make_ego(
            lane_index,
            EGO_START_X,
            p.ego_initial_speed,
            cruise_speed=p.ego_target_speed_mph * MPH,
            acceleration=p.ego_acceleration,
            follow_distance=p.ego_follow_distance_m,
            lane_width=p.lane_width,
            lanes_count=p.lanes_count,
            leader=self.traffic.leader,
            dt=self.dt,
            rule=p.ego_speed_rule,
            lag_s=p.ego_actuation_lag_s,
        )
        self.traffic.populate(self.vehicle)
        self.start_x = EGO_START_X
        self.last_change_time = -math.inf
        self.totals = dict.fromkeys(EPISODE_TOTALS, 0)
        self.totals["sensed_vehicles"] = 0  # summed over decisions; info has the mean
        self.request = LaneRequest(False, lane_index[2], False, False, False)
        self.outcome = DecisionOutcome(speed_mph=self.vehicle.speed / MPH)
        self.reward_terms = dict.fromkeys(reward_terms(self.reward_params, self.outcome), 0.0)
        self.period_s = 0.0

    def _make_traffic(self, road: Road, params: TrafficParams, rng) -> TrafficCore:
        """The configured traffic core, or a lap of the shared fast core the env is attached
        to (`attach`, by `lcbench.env.laps.FastLapsEnv`)."""
        if self._shared is not None:
            from lcbench.env.fast_traffic import FastTraffic

            core, lap = self._shared
            return FastTraffic(road, params, rng, core=core, lap=lap)
        return traffic_core_class(self.params.traffic_core, self.params)(road, params, rng)

    def attach(self, core, lap: int) -> None:
        """Simulate this env's laps as lap `lap` of a fast core shared with other envs."""
        self._shared = (core, lap)

    def _road_network(self, speed_limit: float) -> RoadNetwork:
        p = self.params
        network = RoadNetwork()
        length = EGO_START_X + p.lap_length_m + p.traffic_window_m[1] + ROAD_MARGIN_M
        for lane in range(p.lanes_count):
            lines = [
                LineType.CONTINUOUS_LINE if lane == 0 else LineType.STRIPED,
                LineType.CONTINUOUS_LINE if lane == p.lanes_count - 1 else LineType.NONE,
            ]
            y = lane * p.lane_width
            network.add_lane(
                "0",
                "1",
                StraightLane(
                    [0.0, y],
                    [length, y],
                    width=p.lane_width,
                    line_types=lines,
                    speed_limit=speed_limit,
                ),
            )
        return network

    # ------------------------------------------------------------------ one decision
    def step(self, action):
        """highway-env's step, with a decision period of variable length."""
        self._simulate(action)
        return self._finish_step(action)

    def _finish_step(self, action):
        """After the period: observe, reward, terminated, truncated, info."""
        obs = self.observation_type.observe()
        self.totals["sensed_vehicles"] += self.sensed
        self.reward_terms = self._rewards(action)
        reward = float(sum(self.reward_terms.values()))
        terminated = self._is_terminated()
        truncated = self._is_truncated()
        info = self._info(obs, action)
        self.steps += 1
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def _act(self, action) -> LaneRequest:
        """Read the decision: legal? invalid? allowed by the rule filter? Then command the ego."""
        if not self.action_space.contains(action):
            action = int(np.asarray(action).reshape(-1)[0])
            if not self.action_space.contains(action):
                raise ValueError(f"action must be 0 (keep), 1 (right) or 2 (left), got {action}")
        lane = self.vehicle.band()
        requested = int(action) != KEEP
        target = lane + (1 if int(action) == RIGHT else -1) if requested else lane
        illegal = requested and not 0 <= target < self.params.lanes_count
        legal = requested and not illegal
        invalid = legal and obs_grid.lane_ahead_is_empty(self.observation["grid"], lane)
        vetoed = legal and not self.change_is_safe(target)
        request = LaneRequest(requested, target, illegal, invalid, vetoed)
        if request.executed:
            self.vehicle.target_lane_index = ("0", "1", target)
            self.last_change_time = self.time
        return request

    def _simulate(self, action=None) -> None:
        """Act, then drive the decision period; keeps what happened as `self.outcome`."""
        self._begin_period(action)
        while not self._after_sim_step(self.traffic.step(self.dt)):
            pass
        self._end_period()

    def _begin_period(self, action) -> None:
        """Act on the decision and note where the period starts (a period's first part)."""
        self.request = request = self._act(action)
        lane = request.target if request.executed else self.vehicle.band()
        min_steps = max(1, round(self.params.decision_min_interval_s / self.dt))
        self._period = _Period(
            target_y=lane * self.params.lane_width,
            start_x=self.vehicle.x,
            min_steps=min_steps,
            max_steps=max(min_steps, round(self.params.max_decision_period_s / self.dt)),
        )

    def _after_sim_step(self, events: StepEvents) -> bool:
        """Count one simulation step's collisions; True once the period is over: the ego is
        settled in its lane and the period long enough, or it hit its cap, the lap ended, or
        a collision ends the episode."""
        p, period, ego = self.params, self._period, self.vehicle
        period.steps += 1
        self.time += self.dt
        period.collisions += events.ego_collisions
        if events.traffic_collision_x:
            period.chain += chain_collisions(
                events.traffic_collision_x,
                ego.x,
                self.time - self.last_change_time,
                tuple(p.chain_zone_m),
                p.chain_window_s,
            )
        if self.frame_callback is not None:
            self.frame_callback()
        if period.collisions and p.collision_terminates:
            return True
        if self._lap_over():
            return True
        settled = abs(ego.y - period.target_y) < p.settle_offset_m
        return (period.steps >= period.min_steps and settled) or period.steps >= period.max_steps

    def _end_period(self) -> None:
        """The period's outcome and the episode's running totals."""
        request, period = self.request, self._period
        self.period_s = period.steps * self.dt
        period_m = self.vehicle.x - period.start_x
        self.outcome = DecisionOutcome(
            speed_mph=period_m / max(self.period_s, 1e-9) / MPH,
            collisions=period.collisions,
            chain_collisions=period.chain,
            illegal=request.illegal,
            invalid=request.invalid,
            requested=request.requested,
            executed=request.executed,
            vetoed=request.vetoed,
        )
        for key, value in (
            ("decisions", 1),
            ("lane_changes", int(request.executed)),
            ("lane_change_requests", int(request.requested)),
            ("illegal_requests", int(request.illegal)),
            ("code_lane_changes", int(request.executed or request.illegal)),
            ("collisions", period.collisions),
            ("chain_collisions", period.chain),
            ("rule_vetoes", int(request.vetoed)),
        ):
            self.totals[key] += value

    def rule_filter_allows(self, target_lane: int) -> bool:
        """The rule filter's verdict on a change into target_lane, whether or not it is on:
        the trajectory prediction, the published code's gap rule, or both (`rules.check`)."""
        snap = self.traffic.snapshot()
        in_lane = snap.lane == target_lane
        ego = self.vehicle
        rules, x = self.params.rules, ego.x
        if rules.check in ("gap", "both"):
            gap = snap.x[in_lane] - x
            if np.any((gap < rules.gap_ahead_m) & (gap > -rules.gap_behind_m)):
                return False
        if rules.check == "gap":
            return True
        return self.rule_filter.is_safe(
            x,
            ego.y,
            float(ego.speed),
            target_lane * self.params.lane_width,
            snap.x[in_lane],
            snap.y[in_lane],
            snap.speed[in_lane],
        )

    def change_is_safe(self, target_lane: int) -> bool:
        """May the ego change into target_lane? Always, unless the rule filter is on."""
        return not self.params.rules.enabled or self.rule_filter_allows(target_lane)

    def _rewards(self, action) -> dict[str, float]:
        """The reward of the period just driven, split into named terms that sum to it."""
        return reward_terms(self.reward_params, self.outcome)

    def _is_terminated(self) -> bool:
        return bool(self.params.collision_terminates and self.outcome.collisions > 0)

    def _is_truncated(self) -> bool:
        return self._lap_over()

    def _lap_over(self) -> bool:
        """The lap is driven, or its time is up (`episode_time_limit_s`)."""
        p = self.params
        out_of_time = p.episode_time_limit_s > 0 and self.time >= p.episode_time_limit_s - 1e-9
        return self.distance >= p.lap_length_m or out_of_time

    # ------------------------------------------------------------------ state and info
    @property
    def distance(self) -> float:
        return self.vehicle.x - self.start_x

    def _info(self, obs, action) -> dict:
        t, outcome = self.totals, self.outcome
        return {
            "speed_mph": float(outcome.speed_mph),
            "lane": self.vehicle.band(),
            "lane_changed": bool(outcome.executed),
            "lane_change_requested": bool(outcome.requested),
            "illegal_lane_change": bool(outcome.illegal),
            "invalid_lane_change": bool(outcome.invalid),
            "rule_vetoed": bool(outcome.vetoed),
            "collisions": int(outcome.collisions),
            "chain_collisions": int(outcome.chain_collisions),
            "distance_m": self.distance,
            "time_s": float(self.time),
            "period_s": float(self.period_s),
            "reward_terms": self.reward_terms,
            "sensed_vehicles": self.sensed,
            **{f"episode_{k}": t[k] for k in EPISODE_TOTALS},
            "episode_avg_speed_mph": self.distance / self.time / MPH if self.time > 0 else 0.0,
            "episode_sensed_vehicles": t["sensed_vehicles"] / max(t["decisions"], 1),
        }

    def close(self) -> None:
        """Close the viewer and what the traffic core holds (the SUMO core's simulation)."""
        close_traffic = getattr(getattr(self, "traffic", None), "close", None)
        if close_traffic is not None:
            close_traffic()
        super().close()

    def render(self):
        """Render as highway-env does, also under SDL_VIDEODRIVER=dummy.

        highway-env 1.12 disables its viewer when the dummy video driver is set, which would
        give black frames headless; offscreen drawing needs no display, so it is re-enabled.
        """
        self.traffic.sync_render()
        if self.render_mode == "rgb_array":
            if self.viewer is None:
                self.viewer = EnvViewer(self)
            self.viewer.enabled = True
        return super().render()


__all__ = ["LaneChangeEnv", "ConfigError", "KEEP", "RIGHT", "LEFT"]
