"""K laps driven together, one per agent, each with its own episode seeds.

`Laps.step(actions)` takes one decision per lap (None for a lap that sits out: its agent is
done) and returns each lap's (observation, reward, terminated, truncated, info). A lap that
reaches its decision point first waits for the others: nothing of it moves meanwhile, so each
lap's trajectory is the one it would have alone (tested). `LoopedLaps` does this with K
environments in turn and works with every traffic core; the fast core also steps all laps
inside one set of arrays (`lcbench.env.fast_traffic`).
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym

from lcbench.env.config import EnvConfig

STAGES = {"train": 0, "test": 1}


def episode_seed(run_seed: int, stage: str, episode: int) -> int:
    """Distinct for every (run seed, episode) and disjoint between stages (parity), so a run
    resumed at episode k meets exactly the traffic the uninterrupted run met."""
    return ((run_seed * 1_000_003 + episode) * 2 + STAGES[stage]) % 2**32


Step = tuple[dict, float, bool, bool, dict]


class LoopedLaps:
    """K `LaneChangeEnv`s, lap k reset with `episode_seed(seeds[k], stage, episode)`."""

    def __init__(self, env_cfg: EnvConfig, seeds: Sequence[int], stage: str) -> None:
        from lcbench.env import ENV_ID

        self.seeds, self.stage = list(seeds), stage
        self.envs = [
            gym.make(ENV_ID, config=env_cfg.as_dict(), disable_env_checker=True).unwrapped
            for _ in self.seeds
        ]

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, lap: int, episode: int) -> tuple[dict, dict]:
        return self.envs[lap].reset(seed=episode_seed(self.seeds[lap], self.stage, episode))

    def step(self, actions: Sequence[int | None]) -> list[Step | None]:
        return [
            None if a is None else env.step(a) for env, a in zip(self.envs, actions, strict=True)
        ]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def make_laps(env_cfg: EnvConfig, seeds: Sequence[int], stage: str):
    """The fastest `Laps` for this config: the fast core's joint laps, else looped envs."""
    return LoopedLaps(env_cfg, seeds, stage)
