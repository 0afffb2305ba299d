"""Exploration schedules (docs/paper.md): the report's and the published code's.

`report`: epsilon_0 times the decay per round of updates, never under the floor (a closed form
of the round count). `staged`: the published code's, step by step from the current value,
`epsilon = max(epsilon * decay, floor)` once per round, with the decay and the floor set by the
episode: 0.9 and 0.3 at first, decay 0.99985 from episode 6, floor 0.10 from episode 41 and
0.03 from episode 71 (episodes counted from 1 as in the code; the config counts from 0). A
round is one decision's updates: one gradient step for the paper's learner, sixteen for the
code's, whose epsilon decays once per decision.
"""

from __future__ import annotations

from collections.abc import Sequence

from lcbench.config import EpsilonConfig


def epsilon_report(rounds: int, start: float = 1.0, decay: float = 0.99985, floor: float = 0.03):
    """epsilon_0 times decay per round, never under the floor."""
    return max(floor, start * decay**rounds)


def staged_value(stages: Sequence[Sequence[float]], episode: int, default: float) -> float:
    """The value of the first (until episode, value) stage the episode is before, else default."""
    for until_episode, value in sorted(stages):
        if episode < until_episode:
            return value
    return default


class Epsilon:
    """One agent's exploration rate under `cfg`, advanced once per round of updates."""

    def __init__(self, cfg: EpsilonConfig) -> None:
        self.cfg = cfg
        self.rounds = 0
        self.value = cfg.start  # the staged schedule's running value

    def current(self) -> float:
        c = self.cfg
        if c.schedule == "staged":
            return self.value
        return epsilon_report(self.rounds, c.start, c.decay, c.floor)

    def after_round(self, episode: int) -> None:
        c = self.cfg
        self.rounds += 1
        if c.schedule == "staged":
            decay = staged_value(c.staged_decays, episode, c.decay)
            floor = staged_value(c.staged_floors, episode, c.floor)
            self.value = max(self.value * decay, floor)

    def state_dict(self) -> dict:
        return {"rounds": self.rounds, "value": self.value}

    def load_state_dict(self, state: dict) -> None:
        self.rounds, self.value = state["rounds"], state["value"]
