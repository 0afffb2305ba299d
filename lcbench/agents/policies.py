"""Policies as `obs -> action` callables: the greedy DQN and the non-learning baselines.

The baselines read the scene from the environment they drive (the ego and the traffic
snapshot), not from the grid, the way a rule-based planner reads sensor fusion.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from highway_env.vehicle.behavior import IDMVehicle
from tensordict import TensorDict

from lcbench.agents.network import make_actor
from lcbench.env import KEEP, LEFT, RIGHT
from lcbench.env.ego import MPH
from lcbench.safety import RuleFilter

Policy = Callable[[dict], int]
HELD_UP_LOOKAHEAD_M = 56.0  # the paper's "car ahead" horizon: rows 0..27 of the grid


def greedy_policy(q_network_state: dict) -> Policy:
    """argmax_a Q(s, a) of a trained network through TorchRL's QValueActor."""
    actor = make_actor()
    actor.load_state_dict(q_network_state)
    actor.eval()

    def act(obs: dict) -> int:
        td = TensorDict(
            grid=torch.as_tensor(obs["grid"]).unsqueeze(0),
            ego=torch.as_tensor(obs["ego"]).unsqueeze(0),
            batch_size=[1],
        )
        with torch.no_grad():
            return int(actor(td)["action"])

    return act


def keep_lane_policy(env=None) -> Policy:
    return lambda obs: KEEP


def _scene(env):
    core = env.unwrapped
    ego = core.vehicle
    snap = core.traffic.snapshot()
    return core, ego, float(ego.position[0]), ego.band(), snap


def _candidates(lane: int, lanes: int) -> list[tuple[int, int]]:
    """(action, target lane) for each neighbouring lane that exists."""
    out = []
    if lane > 0:
        out.append((LEFT, lane - 1))
    if lane < lanes - 1:
        out.append((RIGHT, lane + 1))
    return out


def rules_only_policy(env) -> Policy:
    """Wang et al.'s rule-based approach: when a slower car ahead holds the ego up, move to a
    neighbouring lane that passes the rule filter and has more free road ahead; prefer the
    lane with the larger gap."""
    core = env.unwrapped
    rules = core.config["rules"]
    rule_filter = RuleFilter(rules["horizon_steps"], rules["step_s"], rules["threshold_m"])
    lanes = core.config["lanes_count"]
    lane_width = core.config["lane_width"]
    target_speed = core.config["ego_target_speed_mph"] * MPH

    def gap_ahead(snap, x, lane) -> tuple[float, float]:
        ahead = (snap.lane == lane) & (snap.x > x)
        if not ahead.any():
            return float("inf"), float("inf")
        i = np.argmin(np.where(ahead, snap.x, np.inf))
        return float(snap.x[i] - x), float(snap.speed[i])

    def act(obs: dict) -> int:
        _, ego, x, lane, snap = _scene(env)
        gap, lead_speed = gap_ahead(snap, x, lane)
        held_up = gap < HELD_UP_LOOKAHEAD_M and lead_speed < target_speed - 0.5
        if not held_up:
            return KEEP
        best, best_gap = KEEP, gap
        for action, target in _candidates(lane, lanes):
            target_gap, _ = gap_ahead(snap, x, target)
            in_lane = snap.lane == target
            safe = rule_filter.is_safe(
                x,
                float(ego.position[1]),
                float(ego.speed),
                target * lane_width,
                snap.x[in_lane],
                snap.y[in_lane],
                snap.speed[in_lane],
            )
            if safe and target_gap > best_gap:
                best, best_gap = action, target_gap
        return best

    return act


def _idm(speed: float, target_speed: float, gap: float | None, front_speed: float) -> float:
    """highway-env's IDMVehicle.acceleration for a follower at `speed` behind a car `gap` m
    ahead (centre to centre), with its constants."""
    V = IDMVehicle
    a = V.COMFORT_ACC_MAX * (1 - (max(speed, 0.0) / max(target_speed, 1e-6)) ** V.DELTA)
    if gap is not None:
        ab = -V.COMFORT_ACC_MAX * V.COMFORT_ACC_MIN
        d_star = V.DISTANCE_WANTED + speed * V.TIME_WANTED
        d_star += speed * (speed - front_speed) / (2 * np.sqrt(ab))
        a -= V.COMFORT_ACC_MAX * (d_star / max(gap, 1e-3)) ** 2
    return a


def mobil_policy(env) -> Policy:
    """highway-env's MOBIL criterion (IDMVehicle.mobil, its constants) for the ego's lane
    changes: change when the ego gains more than the threshold acceleration and the new
    follower is not made to brake harder than the safe limit. Traffic is assumed to want its
    present speed, which the snapshot gives."""
    core = env.unwrapped
    V = IDMVehicle
    lanes = core.config["lanes_count"]
    target_speed = core.config["ego_target_speed_mph"] * MPH

    def neighbours(snap, x, lane):
        """(gap, speed) of the car ahead and behind in `lane`, None where there is none."""
        in_lane = snap.lane == lane
        ahead = in_lane & (snap.x >= x)
        behind = in_lane & (snap.x < x)
        front = back = None
        if ahead.any():
            i = np.argmin(np.where(ahead, snap.x, np.inf))
            front = (float(snap.x[i] - x), float(snap.speed[i]))
        if behind.any():
            i = np.argmax(np.where(behind, snap.x, -np.inf))
            back = (float(x - snap.x[i]), float(snap.speed[i]))
        return front, back

    def acc(speed, want, front, gap_offset=0.0):
        if front is None:
            return _idm(speed, want, None, 0.0)
        return _idm(speed, want, front[0] + gap_offset, front[1])

    def act(obs: dict) -> int:
        _, ego, x, lane, snap = _scene(env)
        v = float(ego.speed)
        old_front, old_back = neighbours(snap, x, lane)
        self_a = acc(v, target_speed, old_front)
        best, best_gain = KEEP, V.LANE_CHANGE_MIN_ACC_GAIN
        for action, target in _candidates(lane, lanes):
            new_front, new_back = neighbours(snap, x, target)
            if new_back is not None:
                back_gap, back_v = new_back
                # the new follower would have the ego ahead of it instead of new_front
                new_back_pred_a = _idm(back_v, back_v, back_gap, v)
                if new_back_pred_a < -V.LANE_CHANGE_MAX_BRAKING_IMPOSED:
                    continue
                if new_front is not None:
                    new_back_a = _idm(back_v, back_v, back_gap + new_front[0], new_front[1])
                else:
                    new_back_a = _idm(back_v, back_v, None, 0.0)
            else:
                new_back_pred_a = new_back_a = 0.0
            if old_back is not None:
                old_back_gap, old_back_v = old_back
                old_back_a = _idm(old_back_v, old_back_v, old_back_gap, v)
                if old_front is not None:
                    old_back_pred_a = _idm(
                        old_back_v, old_back_v, old_back_gap + old_front[0], old_front[1]
                    )
                else:
                    old_back_pred_a = _idm(old_back_v, old_back_v, None, 0.0)
            else:
                old_back_a = old_back_pred_a = 0.0
            self_pred_a = acc(v, target_speed, new_front)
            gain = (
                self_pred_a
                - self_a
                + V.POLITENESS * (new_back_pred_a - new_back_a + old_back_pred_a - old_back_a)
            )
            if gain > best_gain:
                best, best_gain = action, gain
        return best

    return act


BASELINES: dict[str, Callable] = {
    "keep_lane": keep_lane_policy,
    "rules_only": rules_only_policy,
    "mobil": mobil_policy,
}
