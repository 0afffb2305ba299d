"""Policies as `obs -> action` callables: the greedy DQN and the non-learning baselines.

The baselines read the scene from the environment they drive (its traffic core's neighbour
queries and its rule filter), not from the grid, the way a rule-based planner reads sensor
fusion.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from highway_env.vehicle.behavior import IDMVehicle
from tensordict import TensorDict

from lcbench.agents.network import GRID_SHAPE, LaneChangeQNet, StackedQNet, make_actor, network_of
from lcbench.env import KEEP, LEFT, RIGHT, idm
from lcbench.env.ego import MPH

Policy = Callable[[dict], int]
BatchPolicy = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (grid, ego) batches -> actions
LapsPolicy = Callable[[list], list]  # each lap's observation (None: it is done) -> its action
HELD_UP_LOOKAHEAD_M = 56.0  # the paper's "car ahead" horizon: rows 0..27 of the grid


def greedy_actions(q_network_state: dict) -> BatchPolicy:
    """argmax_a Q(s, a) of a trained network through TorchRL's QValueActor, for a batch:
    grid (B, 45, 3) and ego (B, 3) float32 -> actions (B,) int64 (what the MLflow Model serves)."""
    actor = make_actor(network=network_of(q_network_state))
    actor.load_state_dict(q_network_state)
    actor.eval()

    def act(grid, ego) -> np.ndarray:
        grid, ego = torch.as_tensor(grid), torch.as_tensor(ego)
        td = TensorDict(grid=grid, ego=ego, batch_size=[grid.shape[0]])
        with torch.no_grad():
            return actor(td)["action"].numpy()

    return act


def greedy_policy(q_network_state: dict) -> Policy:
    """The greedy policy for one observation: `greedy_actions` on a batch of one."""
    act = greedy_actions(q_network_state)
    return lambda obs: int(act(obs["grid"][None], obs["ego"][None])[0])


def q_network(q_network_state: dict) -> LaneChangeQNet:
    """The network of a QValueActor's state dict (a checkpoint's, an MLflow Model's)."""
    net = LaneChangeQNet(network_of(q_network_state))
    make_actor(net).load_state_dict(q_network_state)
    return net


class GreedyLaps:
    """The greedy policies of K trained networks driving K laps: one forward pass over all K
    networks (`StackedQNet`), each on its own lap's observation, as the training loop acts
    (TorchRL's QValueActor, which `greedy_actions` uses, holds one network).
    Each agent's Q-values are bit for bit the ones its network gives alone on a batch of one
    (the MLflow Model's, tested), so a lap drives the same whichever laps share the pass; a
    lap that is done acts on zeros and its action is dropped."""

    def __init__(self, q_network_states: list[dict]) -> None:
        nets = [q_network(state) for state in q_network_states]
        if len({net.network for net in nets}) > 1:
            raise ValueError("the laps' networks are not all of one kind")
        self.net = StackedQNet.from_nets(nets, requires_grad=False)

    @torch.no_grad()
    def __call__(self, observations: list) -> list:
        idle = np.zeros(GRID_SHAPE, np.float32), np.zeros(3, np.float32)
        seen = [(o["grid"], o["ego"]) if o is not None else idle for o in observations]
        grid = torch.from_numpy(np.stack([g for g, _ in seen]))[:, None]
        ego = torch.from_numpy(np.stack([e for _, e in seen]))[:, None]
        greedy = self.net(grid, ego).argmax(-1).flatten().tolist()
        return [None if o is None else a for o, a in zip(observations, greedy, strict=True)]


def each_lap(make_policy: Callable[[object], Policy]) -> Callable[[list], LapsPolicy]:
    """K laps driven by one policy each, `make_policy(env)` of the lap's env (the baselines
    read the scene from their env)."""

    def build(envs: list) -> LapsPolicy:
        policies = [make_policy(env) for env in envs]
        return lambda observations: [
            None if o is None else policy(o)
            for policy, o in zip(policies, observations, strict=True)
        ]

    return build


def keep_lane(obs=None) -> int:
    """Never change lanes."""
    return KEEP


def keep_lane_policy(env=None) -> Policy:
    return keep_lane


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
    neighbouring lane that the rule filter allows and that has more free road ahead; prefer the
    lane with the larger gap."""
    core = env.unwrapped
    target_speed = core.params.ego_target_speed_mph * MPH

    def gap_ahead(x: float, lane: int) -> tuple[float, float]:
        found = core.traffic.leader(x, lane)
        return found if found is not None else (float("inf"), float("inf"))

    def act(obs: dict) -> int:
        x, lane = float(core.vehicle.position[0]), core.vehicle.band()
        gap, lead_speed = gap_ahead(x, lane)
        held_up = gap < HELD_UP_LOOKAHEAD_M and lead_speed < target_speed - 0.5
        if not held_up:
            return KEEP
        best, best_gap = KEEP, gap
        for action, target in _candidates(lane, core.params.lanes_count):
            target_gap, _ = gap_ahead(x, target)
            if core.rule_filter_allows(target) and target_gap > best_gap:
                best, best_gap = action, target_gap
        return best

    return act


def mobil_policy(env) -> Policy:
    """highway-env's MOBIL criterion (IDMVehicle.mobil, its constants) for the ego's lane
    changes: change when the ego gains more than the threshold acceleration and the new
    follower is not made to brake harder than the safe limit. Traffic is assumed to want its
    present speed (what the ego can observe of it)."""
    core = env.unwrapped
    V = IDMVehicle
    target_speed = core.params.ego_target_speed_mph * MPH

    def follow(speed: float, front: tuple[float, float] | None, extra_gap: float = 0.0):
        """A follower at `speed` wanting `speed`, behind `front` (gap, speed) + extra_gap."""
        if front is None:
            return idm.acceleration(speed, speed, None)
        return idm.acceleration(speed, speed, front[0] + extra_gap, front[1])

    def act(obs: dict) -> int:
        traffic = core.traffic
        x, lane, v = float(core.vehicle.position[0]), core.vehicle.band(), float(core.vehicle.speed)
        old_front, old_back = traffic.leader(x, lane), traffic.follower(x, lane)
        self_a = _own(v, target_speed, old_front)
        best, best_gain = KEEP, V.LANE_CHANGE_MIN_ACC_GAIN
        for action, target in _candidates(lane, core.params.lanes_count):
            new_front, new_back = traffic.leader(x, target), traffic.follower(x, target)
            new_back_a = new_back_pred_a = 0.0
            if new_back is not None:
                # the new follower would have the ego ahead of it instead of new_front
                new_back_pred_a = follow(new_back[1], (new_back[0], v))
                if new_back_pred_a < -V.LANE_CHANGE_MAX_BRAKING_IMPOSED:
                    continue
                new_back_a = follow(new_back[1], new_front, new_back[0])
            old_back_a = old_back_pred_a = 0.0
            if old_back is not None:
                old_back_a = follow(old_back[1], (old_back[0], v))
                old_back_pred_a = follow(old_back[1], old_front, old_back[0])
            gain = (
                _own(v, target_speed, new_front)
                - self_a
                + V.POLITENESS * (new_back_pred_a - new_back_a + old_back_pred_a - old_back_a)
            )
            if gain > best_gain:
                best, best_gain = action, gain
        return best

    return act


def _own(speed: float, target_speed: float, front: tuple[float, float] | None) -> float:
    if front is None:
        return idm.acceleration(speed, target_speed, None)
    return idm.acceleration(speed, target_speed, front[0], front[1])


BASELINES: dict[str, Callable] = {
    "keep_lane": keep_lane_policy,
    "rules_only": rules_only_policy,
    "mobil": mobil_policy,
}
