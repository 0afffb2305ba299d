"""Exploration schedules of docs/paper.md: the report's and the published code's."""

from __future__ import annotations

from collections.abc import Sequence

from lcbench.config import EpsilonConfig


def epsilon_report(updates: int, start: float = 1.0, decay: float = 0.99985, floor: float = 0.03):
    """epsilon_0 times decay per gradient update, never under the floor."""
    return max(floor, start * decay**updates)


def epsilon_staged(
    updates: int,
    episode: int,
    start: float = 1.0,
    decay: float = 0.99985,
    floor: float = 0.03,
    staged_floors: Sequence[Sequence[float]] = ((40, 0.3), (70, 0.1)),
) -> float:
    """The code's variant: the floor is 0.3 before episode 40, 0.10 before 70, then `floor`."""
    stage_floor = floor
    for until_episode, value in sorted(staged_floors, reverse=True):
        if episode < until_episode:
            stage_floor = value
    return max(stage_floor, start * decay**updates)


def make_schedule(cfg: EpsilonConfig):
    """A function (updates, episode) -> epsilon built from `agent.epsilon`."""
    kw = dict(start=cfg.start, decay=cfg.decay, floor=cfg.floor)
    if cfg.schedule == "staged":
        floors = [tuple(f) for f in cfg.staged_floors]
        return lambda updates, episode: epsilon_staged(updates, episode, staged_floors=floors, **kw)
    return lambda updates, episode: epsilon_report(updates, **kw)
