"""Hand-placed scenes for the environment's tests: the ego and a few cars at chosen gaps, lanes
and speeds, nothing else on the road, and a recorder of the ego's state at every step."""

from __future__ import annotations

import numpy as np

from lcbench.env import LaneChangeEnv

MPH = 0.44704  # m/s per mile per hour, written out again on purpose
DT = 1.0 / 15.0
KEEP, RIGHT, LEFT = 0, 1, 2
EGO_X = 200.0


def make(**config) -> LaneChangeEnv:
    env = LaneChangeEnv(config={"lap_length_m": 400.0, **config})
    env.reset(seed=0)
    return env


def scene(env: LaneChangeEnv, ego_lane: int, ego_speed: float, cars=(), ego_dy=0.0) -> None:
    """The ego at (x = 200, lane, speed), cars at (dx, lane, speed): nothing else on the road.
    A car given as (dx, lane, speed, desired) has its own desired speed."""
    ego = env.vehicle
    ego.position = np.array([EGO_X, ego_lane * 4.0 + ego_dy])
    ego.heading = 0.0
    ego.speed = ego_speed
    ego.target_lane_index = ("0", "1", ego_lane)
    ego.on_state_update()
    placed = [(EGO_X + car[0], car[1], car[2], car[-1]) for car in cars]
    env.traffic.place(placed)
    env.observation_type.observe()


class Recorder:
    """The ego's (x, y, speed) after every simulation step of the next decision periods."""

    def __init__(self, env: LaneChangeEnv) -> None:
        self.env = env
        self.start_x = float(env.vehicle.position[0])
        self.x: list[float] = []
        self.y: list[float] = []
        self.speed: list[float] = []
        env.frame_callback = self._record

    def _record(self) -> None:
        ego = self.env.vehicle
        self.x.append(float(ego.position[0]))
        self.y.append(float(ego.position[1]))
        self.speed.append(float(ego.speed))

    @property
    def mean_mph(self) -> float:
        return (self.x[-1] - self.start_x) / (len(self.x) * DT) / MPH


def step(env, action, **scene_kwargs):
    scene(env, **scene_kwargs)
    rec = Recorder(env)
    _, reward, terminated, truncated, info = env.step(action)
    return rec, reward, info
