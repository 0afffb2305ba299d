"""`lcbench/LaneChange-v0`: one lap of a Udacity-like 3-lane highway, one lane decision at a time.

The agent only decides lanes; a rule-based speed controller drives the ego along, and each
decision is asked for once the ego is settled in a lane, at least a second after the last one.
Traffic lives behind `TrafficCore`, the state is the paper's grid (`observation`), the reward
comes from `reward`, and the rule filter from `lcbench.safety`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork

from lcbench.env import observation as obs_grid
from lcbench.env.config import DEFAULTS, ConfigError, merged, validate
from lcbench.env.ego import MPH, EgoVehicle
from lcbench.env.reward import DecisionOutcome, reward_params, reward_terms
from lcbench.env.traffic import HighwayEnvTraffic, TrafficCore, TrafficParams
from lcbench.safety import RuleFilter

KEEP, RIGHT, LEFT = 0, 1, 2
EGO_START_X = 200.0
ROAD_MARGIN_M = 200.0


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


def traffic_core_class(name: str) -> type[TrafficCore]:
    if name == "highway_env":
        return HighwayEnvTraffic
    from lcbench.env.fast_traffic import FastTraffic

    return FastTraffic


class LaneChangeEnv(AbstractEnv):
    """The lane-change decision task of Wang et al. (2019) on highway-env."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 15}

    def __init__(self, config: dict | None = None, render_mode: str | None = None):
        self.frame_callback: Callable[[], None] | None = None
        super().__init__(config, render_mode)

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "observation": {"type": "lcbench.PaperGrid"},
                "action": {"type": "lcbench.LaneDecision"},
                "screen_width": 900,
                "screen_height": 180,
                "centering_position": [0.35, 0.5],
                "scaling": 5.0,
            }
        )
        config.update(merged(DEFAULTS, {}))
        return config

    def configure(self, config: dict | None) -> None:
        self.config = validate(merged(self.config, config))
        super().configure(None)

    # Spaces are fixed by the paper; highway-env's observation/action factories are not used.
    def define_spaces(self) -> None:
        self.observation_type = None
        self.action_type = None
        self.observation_space = obs_grid.observation_space(self.config["lanes_count"])
        self.action_space = spaces.Discrete(3)

    # ------------------------------------------------------------------ scene
    def _reset(self) -> None:
        c = self.config
        self.dt = 1.0 / c["simulation_frequency"]
        self.reward_params = reward_params(c["reward"], c["reward_overrides"])
        rules = c["rules"]
        self.rule_filter = (
            RuleFilter(rules["horizon_steps"], rules["step_s"], rules["threshold_m"])
            if rules["enabled"]
            else None
        )
        speed_limit = c["speed_limit_mph"] * MPH
        self.road = Road(
            network=self._road_network(speed_limit),
            np_random=self.np_random,
            record_history=c["show_trajectories"],
        )
        window = tuple(c["traffic_window_m"])
        params = TrafficParams(
            lanes_count=c["lanes_count"],
            lane_width=c["lane_width"],
            vehicles_count=int(
                round(c["traffic_density"] * c["lanes_count"] * (window[1] - window[0]) / 1000)
            ),
            window=window,
            speed_range=tuple(c["traffic_speed_range"]),
        )
        traffic_rng = np.random.default_rng(self.np_random.integers(2**63))
        self.traffic = traffic_core_class(c["traffic_core"])(self.road, params, traffic_rng)
        middle = c["lanes_count"] // 2
        lane_index = ("0", "1", middle)
        self.vehicle = EgoVehicle(
            self.road,
            self.road.network.get_lane(lane_index).position(EGO_START_X, 0.0),
            speed=c["ego_initial_speed"],
            target_lane_index=lane_index,
            cruise_speed=c["ego_target_speed_mph"] * MPH,
            acceleration=c["ego_acceleration"],
            follow_distance=c["ego_follow_distance_m"],
            lane_width=c["lane_width"],
            lanes_count=c["lanes_count"],
            leader=self.traffic.leader,
            dt=self.dt,
        )
        self.traffic.populate(self.vehicle)
        self.start_x = EGO_START_X
        self.time = 0.0
        self.last_change_time = -math.inf
        self.totals = dict.fromkeys(
            ("lane_changes", "collisions", "chain_collisions", "rule_vetoes", "decisions"), 0
        )

    def _road_network(self, speed_limit: float) -> RoadNetwork:
        c = self.config
        network = RoadNetwork()
        length = EGO_START_X + c["lap_length_m"] + c["traffic_window_m"][1] + ROAD_MARGIN_M
        lanes = c["lanes_count"]
        for lane in range(lanes):
            y = lane * c["lane_width"]
            lines = [
                LineType.CONTINUOUS_LINE if lane == 0 else LineType.STRIPED,
                LineType.CONTINUOUS_LINE if lane == lanes - 1 else LineType.NONE,
            ]
            network.add_lane(
                "0",
                "1",
                StraightLane(
                    [0.0, y],
                    [length, y],
                    width=c["lane_width"],
                    line_types=lines,
                    speed_limit=speed_limit,
                ),
            )
        return network

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super(AbstractEnv, self).reset(seed=seed, options=options)
        if options and "config" in options:
            self.configure(options["config"])
        self.define_spaces()
        self.steps = 0
        self.done = False
        self._reset()
        self._observation = self._observe()
        info = self._info(DecisionOutcome(speed_mph=self.vehicle.speed / MPH), False, 0.0)
        info["reward_terms"] = dict.fromkeys(
            reward_terms(self.reward_params, DecisionOutcome(speed_mph=0.0)), 0.0
        )
        if self.render_mode == "human":
            self.render()
        return self._public_observation(), info

    def _public_observation(self) -> dict[str, np.ndarray]:
        """A copy, so wrappers that convert arrays in place cannot alter the env's own state."""
        return {key: value.copy() for key, value in self._observation.items()}

    # ------------------------------------------------------------------ decisions
    def step(self, action):
        if not self.action_space.contains(action):
            action = int(np.asarray(action).reshape(-1)[0])
            if not self.action_space.contains(action):
                raise ValueError(f"action must be 0 (keep), 1 (right) or 2 (left), got {action}")
        action = int(action)
        ego = self.vehicle
        lane = ego.band()
        requested = action != KEEP
        target = lane + (1 if action == RIGHT else -1) if requested else lane
        illegal = requested and not 0 <= target < self.config["lanes_count"]
        invalid = (
            requested
            and not illegal
            and obs_grid.lane_ahead_is_empty(self._observation["grid"], lane)
        )
        vetoed = requested and not illegal and not self.change_is_safe(target)
        executed = requested and not illegal and not vetoed
        if executed:
            ego.target_lane_index = ("0", "1", target)
            self.last_change_time = self.time

        collisions, chain, period_s, period_m = self._simulate_period(target if executed else lane)
        outcome = DecisionOutcome(
            speed_mph=period_m / max(period_s, 1e-9) / MPH,
            collisions=collisions,
            chain_collisions=chain,
            illegal=illegal,
            invalid=invalid,
            requested=requested,
            executed=executed,
            vetoed=vetoed,
        )
        self.totals["decisions"] += 1
        self.totals["lane_changes"] += int(executed)
        self.totals["collisions"] += collisions
        self.totals["chain_collisions"] += chain
        self.totals["rule_vetoes"] += int(vetoed)
        terms = reward_terms(self.reward_params, outcome)
        reward = float(sum(terms.values()))
        self._observation = self._observe()
        terminated = bool(self.config["collision_terminates"] and collisions > 0)
        truncated = self.distance >= self.config["lap_length_m"]
        self.steps += 1
        info = self._info(outcome, executed, period_s)
        info["reward_terms"] = terms
        if self.render_mode == "human":
            self.render()
        return self._public_observation(), reward, terminated, truncated, info

    def change_is_safe(self, target_lane: int) -> bool:
        """The rule filter's verdict on a change into target_lane (always safe when it is off)."""
        if self.rule_filter is None:
            return True
        snap = self.traffic.snapshot()
        in_lane = snap.lane == target_lane
        ego = self.vehicle
        return self.rule_filter.is_safe(
            float(ego.position[0]),
            float(ego.position[1]),
            float(ego.speed),
            target_lane * self.config["lane_width"],
            snap.x[in_lane],
            snap.y[in_lane],
            snap.speed[in_lane],
        )

    def _simulate_period(self, target_lane: int) -> tuple[int, int, float, float]:
        """Simulate until the ego is settled in target_lane and the period is long enough."""
        c = self.config
        ego = self.vehicle
        min_steps = max(1, round(c["decision_min_interval_s"] / self.dt))
        max_steps = max(min_steps, round(c["max_decision_period_s"] / self.dt))
        target_y = target_lane * c["lane_width"]
        chain_lo, chain_hi = c["chain_zone_m"]
        start_x = float(ego.position[0])
        collisions = chain = steps = 0
        while True:
            events = self.traffic.step(self.dt)
            steps += 1
            self.time += self.dt
            collisions += events.ego_collisions
            if events.traffic_collision_x:
                chain += chain_collisions(
                    events.traffic_collision_x,
                    float(ego.position[0]),
                    self.time - self.last_change_time,
                    (chain_lo, chain_hi),
                    c["chain_window_s"],
                )
            if self.frame_callback is not None:
                self.frame_callback()
            if collisions and c["collision_terminates"]:
                break
            if self.distance >= c["lap_length_m"]:
                break
            settled = abs(ego.position[1] - target_y) < c["settle_offset_m"]
            if (steps >= min_steps and settled) or steps >= max_steps:
                break
        return collisions, chain, steps * self.dt, float(ego.position[0]) - start_x

    # ------------------------------------------------------------------ state and info
    @property
    def distance(self) -> float:
        return float(self.vehicle.position[0]) - self.start_x

    def _observe(self) -> dict[str, np.ndarray]:
        snap = self.traffic.snapshot()
        ego = self.vehicle
        return obs_grid.encode(
            float(ego.position[0]),
            ego.band(),
            float(ego.speed) / MPH,
            snap.x,
            snap.lane,
            snap.speed / MPH,
            self.config["lanes_count"],
        )

    def _info(self, outcome: DecisionOutcome, executed: bool, period_s: float) -> dict:
        t = self.totals
        return {
            "speed_mph": float(outcome.speed_mph),
            "lane": self.vehicle.band(),
            "lane_changed": bool(executed),
            "lane_change_requested": bool(outcome.requested),
            "illegal_lane_change": bool(outcome.illegal),
            "invalid_lane_change": bool(outcome.invalid),
            "rule_vetoed": bool(outcome.vetoed),
            "collisions": int(outcome.collisions),
            "chain_collisions": int(outcome.chain_collisions),
            "distance_m": self.distance,
            "time_s": float(self.time),
            "period_s": float(period_s),
            "episode_lane_changes": t["lane_changes"],
            "episode_collisions": t["collisions"],
            "episode_chain_collisions": t["chain_collisions"],
            "episode_rule_vetoes": t["rule_vetoes"],
            "episode_decisions": t["decisions"],
            "episode_avg_speed_mph": self.distance / self.time / MPH if self.time > 0 else 0.0,
        }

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
