"""The test stage's episodes: fixed policies, test-stage episode seeds, no learning."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from tqdm import tqdm

from lcbench.agents.policies import LapsPolicy, each_lap
from lcbench.env import EnvConfig
from lcbench.env.laps import LoopedLaps
from lcbench.names import EPISODE_INFO, TEST_SUMMARIES


def run_episodes(
    env_cfg: EnvConfig,
    make_policy: Callable[[object], Callable[[dict], int]],
    run_seed: int,
    episodes: int | Sequence[int],
    progress: bool = True,
    on_reset: Callable[[object], None] | None = None,
) -> list[dict]:
    """Drive `make_policy(env)` for `episodes` test laps (a count, or which of them: a lap is
    a function of its seed alone, so any of them can be driven again on its own); one metrics
    dict per episode. `on_reset(env)` runs after each lap's reset (lcbench.anatomy watches)."""
    laps = LoopedLaps(env_cfg, [run_seed], "test")
    try:
        return run_laps(laps, each_lap(make_policy), episodes, progress, on_reset)[0]
    finally:
        laps.close()


def run_laps(
    laps: LoopedLaps,
    make_policy: Callable[[list], LapsPolicy],
    episodes: int | Sequence[int],
    progress: bool = True,
    on_reset: Callable[[object], None] | None = None,
) -> list[list[dict]]:
    """`episodes` test laps of each of `laps`' seeds, driven together (`make_policy(envs)`
    acts for all laps at once; a lap whose episodes are done sits out): per seed, one metrics
    dict per episode, the same as that seed's laps driven alone."""
    which = list(range(episodes)) if isinstance(episodes, int) else list(episodes)
    policy = make_policy(laps.envs)
    count = len(laps)
    done = [0] * count  # episodes finished per lap
    records: list[list[dict]] = [[] for _ in range(count)]
    totals = [0.0] * count
    bar = tqdm(total=count * len(which), desc="test", disable=not progress, leave=False)

    def start(lap: int):
        if done[lap] == len(which):
            return None
        obs, _ = laps.reset(lap, which[done[lap]])
        if on_reset is not None:
            on_reset(laps.envs[lap])
        return obs

    observations = [start(lap) for lap in range(count)]
    while any(o is not None for o in observations):
        for lap, step in enumerate(laps.step(policy(observations))):
            if step is None:
                continue
            obs, reward, terminated, truncated, info = step
            totals[lap] += float(reward)
            observations[lap] = obs
            if not (terminated or truncated):
                continue
            record = {"episode": which[done[lap]], "return": totals[lap]}
            record.update({name: float(info[key]) for name, key in EPISODE_INFO.items()})
            records[lap].append(record)
            totals[lap], done[lap] = 0.0, done[lap] + 1
            observations[lap] = start(lap)
            bar.update()
            bar.set_postfix(speed=f"{record['avg_speed_mph']:.1f}", lc=int(record["lane_changes"]))
    bar.close()
    return records


def summarize(records: list[dict]) -> dict[str, float]:
    """The test run's summaries (`names.TEST_SUMMARIES`): the safety rate (share of episodes
    without a collision) and means over its episodes."""
    n = len(records)
    out = {}
    for summary, (metric, reduce) in TEST_SUMMARIES.items():
        values = [r[metric] for r in records]
        out[summary] = (
            sum(v == 0 for v in values) / n if reduce == "share_zero" else sum(values) / n
        )
    return out
