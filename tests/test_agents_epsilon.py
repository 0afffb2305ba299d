"""Exploration schedules: the report's and the published code's."""

from __future__ import annotations

import math

import pytest

from lcbench.agents.epsilon import epsilon_report, epsilon_staged, make_schedule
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


def test_staged_epsilon_schedule_uses_the_codes_floors():
    assert epsilon_staged(20_000, episode=10) == 0.3  # 0.99985**20000 = 0.0498 < 0.3
    assert epsilon_staged(20_000, episode=39) == 0.3
    assert epsilon_staged(20_000, episode=40) == 0.1
    assert epsilon_staged(20_000, episode=70) == pytest.approx(0.99985**20_000)
    assert epsilon_staged(30_000, episode=70) == 0.03
    assert epsilon_staged(100, episode=0) == pytest.approx(0.99985**100)
    cfg = EpsilonConfig(schedule="staged", staged_floors=[[40.0, 0.3], [70.0, 0.1]])
    assert make_schedule(cfg)(20_000, 50) == 0.1
    cfg.schedule = "report"
    assert make_schedule(cfg)(20_000, 50) == pytest.approx(0.0498, 1e-2)
