"""Exploration schedules: the report's (closed form) and the published code's (step by step),
each against a direct transcription of its rule."""

from __future__ import annotations

import math

import pytest

from lcbench.agents.epsilon import Epsilon, epsilon_report
from lcbench.config import EpsilonConfig


def test_report_epsilon_schedule():
    assert epsilon_report(0) == 1.0
    assert epsilon_report(1) == pytest.approx(0.99985)
    assert epsilon_report(1000) == pytest.approx(0.99985**1000)  # ~0.861
    assert epsilon_report(10_000) == pytest.approx(0.2231, abs=1e-4)
    floor_at = math.ceil(math.log(0.03) / math.log(0.99985))  # ~23,376 updates
    assert epsilon_report(floor_at - 1) > 0.03
    assert epsilon_report(floor_at) == 0.03
    assert epsilon_report(33_000) == 0.03


def code_epsilon(rounds_per_episode: list[int]) -> list[float]:
    """The published code's rule as written in docs/paper.md, episodes counted from 1: start
    1.0; per replay, epsilon = max(epsilon * decay, floor); decay 0.9 and floor 0.3 at first,
    decay 0.99985 from episode 6, floor 0.10 from episode 41, 0.03 from episode 71."""
    epsilon, after = 1.0, []
    for episode, rounds in enumerate(rounds_per_episode, start=1):
        decay = 0.9 if episode < 6 else 0.99985
        floor = 0.3 if episode < 41 else 0.10 if episode < 71 else 0.03
        for _ in range(rounds):
            epsilon = max(epsilon * decay, floor)
        after.append(epsilon)
    return after


def test_the_staged_schedule_is_the_published_codes():
    rounds = [330] * 100
    expected = code_epsilon(rounds)
    schedule = Epsilon(EpsilonConfig(schedule="staged"))
    got = []
    for episode, n in enumerate(rounds):  # the config counts episodes from 0
        for _ in range(n):
            schedule.after_round(episode)
        got.append(schedule.current())
    assert got == pytest.approx(expected, rel=0, abs=0)  # the same floats, step for step
    assert got[0] == 0.3  # 0.9 decay reaches the floor within the first episode
    assert got[4] == 0.3 and got[39] == 0.3  # 0.99985 from episode 6 cannot go under 0.3
    assert 0.10 < got[45] < 0.3 and got[69] == pytest.approx(0.1)
    # from 0.3 to the 0.10 floor takes ln(1/3) / ln(0.99985) ~ 7,324 rounds (~22 episodes)
    assert sum(1 for g in got[40:] if g > 0.1) == math.ceil(7324 / 330) - 1
    assert got[-1] == pytest.approx(max(0.03, 0.1 * 0.99985 ** (330 * 30)), abs=1e-12)


def test_the_staged_schedule_resumes_from_its_state():
    a = Epsilon(EpsilonConfig(schedule="staged"))
    for episode in range(50):
        a.after_round(episode)
    b = Epsilon(EpsilonConfig(schedule="staged"))
    b.load_state_dict(a.state_dict())
    for episode in range(50, 60):
        a.after_round(episode)
        b.after_round(episode)
    assert a.current() == b.current() and a.rounds == b.rounds == 60


def test_the_report_schedule_counts_rounds():
    schedule = Epsilon(EpsilonConfig())
    for _ in range(1000):
        schedule.after_round(0)
    assert schedule.current() == epsilon_report(1000)


def test_the_report_schedule_uses_the_configured_start_decay_and_floor():
    # 0.9 halved per round, floored at 0.1: 0.9, 0.45, 0.225, 0.1125, then 0.05625 -> 0.1.
    schedule = Epsilon(EpsilonConfig(start=0.9, decay=0.5, floor=0.1))
    got = [schedule.current()]
    for _ in range(5):
        schedule.after_round(0)
        got.append(schedule.current())
    assert got == pytest.approx([0.9, 0.45, 0.225, 0.1125, 0.1, 0.1], rel=1e-15)
