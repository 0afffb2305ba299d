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
import numpy as np

from lcbench.env.config import EnvConfig
from lcbench.errors import ConfigError

STAGES = {"train": 0, "test": 1}


def episode_seed(run_seed: int, stage: str, episode: int) -> int:
    """Distinct for every (run seed, episode) and disjoint between stages (parity), so a run
    resumed at episode k meets exactly the traffic the uninterrupted run met."""
    return ((run_seed * 1_000_003 + episode) * 2 + STAGES[stage]) % 2**32


Step = tuple[dict, float, bool, bool, dict]


EnvConfigs = EnvConfig | Sequence[EnvConfig]


def per_lap(env_cfg: EnvConfigs, laps: int) -> list[EnvConfig]:
    """Each lap's env config: one for all, or one per lap (laps of one job may differ in the
    ego's reward and rules, `lcbench.config.POOLED_ENV_FIELDS`)."""
    if isinstance(env_cfg, EnvConfig):
        return [env_cfg] * laps
    if len(env_cfg) != laps:
        raise ValueError(f"{len(env_cfg)} env configs for {laps} laps")
    return list(env_cfg)


class LoopedLaps:
    """K `LaneChangeEnv`s, lap k reset with `episode_seed(seeds[k], stage, episode)`, each with
    its env config (`env_cfg`: one for all laps, or one per lap)."""

    def __init__(self, env_cfg: EnvConfigs, seeds: Sequence[int], stage: str) -> None:
        from lcbench.env import ENV_ID

        self.seeds, self.stage = list(seeds), stage
        self.env_cfgs = per_lap(env_cfg, len(self.seeds))
        self.envs = [
            gym.make(ENV_ID, config=c.as_dict(), disable_env_checker=True).unwrapped
            for c in self.env_cfgs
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


class FastLapsEnv(LoopedLaps):
    """K `LaneChangeEnv`s whose traffic is one `FastLaps` core: each env decides for its lap
    (act, reward, info), and every simulation step moves all laps still in their decision
    period in the same numpy calls. Needs `traffic_core: fast`."""

    def __init__(self, env_cfg: EnvConfigs, seeds: Sequence[int], stage: str) -> None:
        from highway_env.road.road import Road

        from lcbench.env.ego import MPH
        from lcbench.env.fast_traffic import FastLaps

        super().__init__(env_cfg, seeds, stage)
        env_cfg = self.env_cfgs[0]  # the road and the clock are every lap's
        first = self.envs[0]
        road = Road(network=first._road_network(env_cfg.speed_limit_mph * MPH))
        self.core = FastLaps(len(self.envs), road)
        for lap, env in enumerate(self.envs):
            env.attach(self.core, lap)
        self.dt = 1.0 / env_cfg.simulation_frequency

    def step(self, actions: Sequence[int | None]) -> list[Step | None]:
        playing = [k for k, a in enumerate(actions) if a is not None]
        for k in playing:
            self.envs[k]._begin_period(actions[k])
        running = np.zeros(len(self.envs), dtype=bool)
        running[playing] = True
        driving = playing  # the laps still in their decision period, as a list (cheaper)
        while driving:
            events = self.core.step(running, self.dt)
            over = [k for k in driving if self.envs[k]._after_sim_step(events[k])]
            if over:
                running[over] = False
                driving = [k for k in driving if running[k]]
        results: list[Step | None] = [None] * len(self.envs)
        for k in playing:
            self.envs[k]._end_period()
            results[k] = self.envs[k]._finish_step(actions[k])
        return results


def joint_laps(env_cfg: EnvConfig) -> bool:
    """Whether one process can drive several laps of this env at once (libsumo cannot)."""
    return env_cfg.traffic_core != "sumo"


def make_laps(env_cfg: EnvConfigs, seeds: Sequence[int], stage: str) -> LoopedLaps:
    """The fastest laps for this config (or these, one per lap): one fast core for all laps,
    else looped envs.

    `traffic_core: sumo` drives one lap per process: libsumo runs one simulation per process
    (`lcbench.env.sumo_traffic`), so more laps are refused here, in one line, before any env
    is made."""
    first = per_lap(env_cfg, len(seeds))[0]
    if not joint_laps(first) and len(seeds) > 1:
        raise ConfigError(
            f"traffic_core=sumo runs one lap per process (libsumo), got {len(seeds)} seeds "
            "in one job; use seeds_per_job 1 (or one seed per run)"
        )
    if first.traffic_core == "fast":
        return FastLapsEnv(env_cfg, seeds, stage)
    return LoopedLaps(env_cfg, seeds, stage)
