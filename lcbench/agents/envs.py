"""The lane-change env for an agent: per-episode seeds, TorchRL wrapping, episode metrics.

Every episode is reset with a seed derived from (run seed, stage, episode index). A run that
resumes at episode k therefore meets exactly the traffic the uninterrupted run met, and the
train and test stages never share an episode seed (train seeds are even, test seeds odd).
"""

from __future__ import annotations

import time

import gymnasium as gym
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import GymWrapper, RewardSum, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader

import lcbench  # noqa: F401  (registers lcbench/LaneChange-v0)
from lcbench.env import ENV_ID, EnvConfig
from lcbench.names import EPISODE_INFO

STAGES = {"train": 0, "test": 1}


def episode_seed(run_seed: int, stage: str, episode: int) -> int:
    """Distinct for every (run seed, episode) and disjoint between stages (parity)."""
    return ((run_seed * 1_000_003 + episode) * 2 + STAGES[stage]) % 2**32


class SeededEpisodes(gym.Wrapper):
    """Reset each episode with `episode_seed(...)`; also clocks time spent in the simulator."""

    def __init__(self, env: gym.Env, run_seed: int, stage: str, first_episode: int = 0):
        super().__init__(env)
        self.run_seed = run_seed
        self.stage = stage
        self.next_episode = first_episode
        self.sim_seconds = 0.0

    def reset(self, *, seed=None, options=None):
        if seed is None:
            seed = episode_seed(self.run_seed, self.stage, self.next_episode)
            self.next_episode += 1
        t0 = time.perf_counter()
        out = self.env.reset(seed=seed, options=options)
        self.sim_seconds += time.perf_counter() - t0
        return out

    def step(self, action):
        t0 = time.perf_counter()
        out = self.env.step(action)
        self.sim_seconds += time.perf_counter() - t0
        return out


def make_gym_env(
    env_cfg: EnvConfig, run_seed: int, stage: str, first_episode: int = 0, **kw
) -> SeededEpisodes:
    """A plain Gymnasium env (used by the test stage and the non-learning policies)."""
    env = gym.make(ENV_ID, config=env_cfg.as_dict(), disable_env_checker=True, **kw)
    return SeededEpisodes(env, run_seed, stage, first_episode)


class EpisodeInfoReader(BaseInfoDictReader):
    """Write the info's running episode totals (`names.EPISODE_INFO`) into one float64 tensor,
    `episode_stats`; the values at an episode's last step are that episode's metrics.

    One tensor per step keeps the per-step TensorDict cost small (TorchRL's default reader
    also fails on plain Python numbers).
    """

    def __init__(self) -> None:
        self.keys = list(EPISODE_INFO.values())
        self._spec = Composite(
            episode_stats=Unbounded((len(self.keys),), dtype=torch.float64), shape=()
        )

    def __call__(self, info: dict, tensordict: TensorDictBase) -> TensorDictBase:
        values = [float(info[k]) for k in self.keys]
        tensordict.set("episode_stats", torch.tensor(values, dtype=torch.float64))
        return tensordict

    @property
    def info_spec(self):
        return self._spec


def make_torchrl_env(env_cfg: EnvConfig, run_seed: int, stage: str, first_episode: int = 0):
    """TorchRL's GymWrapper around the seeded env, with the episode return summed by
    `RewardSum` (key `episode_reward`); returns (torchrl_env, seeded_gym_env)."""
    seeded = make_gym_env(env_cfg, run_seed, stage, first_episode)
    base = GymWrapper(seeded, device="cpu", categorical_action_encoding=True)
    base.set_info_dict_reader(EpisodeInfoReader())
    env = TransformedEnv(base, RewardSum())
    seeded.next_episode = first_episode  # wrapping may have reset once; start counting here
    return env, seeded


def episode_metrics(stats: torch.Tensor) -> dict[str, float]:
    """`episode_stats` of an episode's last step as named metrics."""
    return dict(zip(EPISODE_INFO, stats.reshape(-1).tolist(), strict=True))
