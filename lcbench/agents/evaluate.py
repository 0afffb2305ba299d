"""The test stage's episodes: a fixed policy, test-stage episode seeds, no learning."""

from __future__ import annotations

from collections.abc import Callable

from tqdm import tqdm

from lcbench.agents.envs import EPISODE_INFO, make_gym_env


def run_episodes(
    env_cfg: dict,
    make_policy: Callable[[object], Callable[[dict], int]],
    run_seed: int,
    episodes: int,
    progress: bool = True,
) -> list[dict]:
    """Drive `make_policy(env)` for `episodes` test laps; one metrics dict per episode."""
    env = make_gym_env(env_cfg, run_seed, "test")
    policy = make_policy(env)
    records = []
    bar = tqdm(range(episodes), desc="test", disable=not progress, leave=False)
    for episode in bar:
        env.next_episode = episode
        obs, info = env.reset()
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        record = {"episode": episode, "return": total}
        record.update({name: float(info[key]) for name, key in EPISODE_INFO.items()})
        records.append(record)
        bar.set_postfix(speed=f"{record['avg_speed_mph']:.1f}", lc=int(record["lane_changes"]))
    env.close()
    return records


def summarize(records: list[dict]) -> dict[str, float]:
    """The test run's summaries: safety rate and means over its episodes."""
    n = len(records)
    return {
        "test/safety_rate": sum(r["collisions"] == 0 for r in records) / n,
        "test/mean_avg_speed_mph": sum(r["avg_speed_mph"] for r in records) / n,
        "test/mean_lane_changes": sum(r["lane_changes"] for r in records) / n,
        "test/mean_collisions": sum(r["collisions"] for r in records) / n,
        "test/mean_return": sum(r["return"] for r in records) / n,
    }
