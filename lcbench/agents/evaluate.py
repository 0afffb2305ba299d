"""The test stage's episodes: a fixed policy, test-stage episode seeds, no learning."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from tqdm import tqdm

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
    env = laps.envs[0]
    policy = make_policy(env)
    records = []
    which = range(episodes) if isinstance(episodes, int) else episodes
    bar = tqdm(which, desc="test", disable=not progress, leave=False)
    for episode in bar:
        obs, info = laps.reset(0, episode)
        if on_reset is not None:
            on_reset(env)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        record = {"episode": episode, "return": total}
        record.update({name: float(info[key]) for name, key in EPISODE_INFO.items()})
        records.append(record)
        bar.set_postfix(speed=f"{record['avg_speed_mph']:.1f}", lc=int(record["lane_changes"]))
    laps.close()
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
