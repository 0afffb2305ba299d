"""Hostile values for every numeric key of the run's schema: one line naming the key, exit
status 2, and nothing created in the store.

The entry point is called in-process (`pipelines.train.main` with sys.argv set), so hundreds of
drawn values stay fast. The keys come from walking `lcbench.config.Config`'s dataclasses: each
field that declares bounds (`lcbench.checks.number` and `pair`)."""

from __future__ import annotations

import dataclasses
import math
import sys
import uuid

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pipelines.train
from lcbench.config import MAX_SEED, Config

BASE = ["env=smoke", "method=keep_lane", "test.episodes=1", "progress=false"]


def numeric_keys(obj=None, prefix: str = "") -> dict[str, tuple]:
    """Dotted key -> (kind, low, high, open_low, is_int) for every bounded field."""
    obj = obj if obj is not None else Config()
    keys = {}
    for f in dataclasses.fields(obj):
        value, key = getattr(obj, f.name), f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            keys.update(numeric_keys(value, f"{key}."))
        elif "range" in f.metadata:
            low, high, open_low = f.metadata["range"]
            keys[key] = ("number", low, high, open_low, isinstance(value, int))
        elif "pair" in f.metadata:
            low, high = f.metadata["pair"]
            keys[key] = ("pair", low, high, False, False)
    return keys


KEYS = {**numeric_keys(), "seeds": ("list", 0, MAX_SEED, False, True)}  # a list of seeds


def test_the_walk_finds_the_keys_of_every_part():
    for key in ("seed", "threads", "agent.lr", "train.episodes", "test.video_fps"):
        assert KEYS[key][0] == "number"
    for key in ("env.lap_length_m", "env.traffic_density", "env.rules.horizon_steps"):
        assert KEYS[key][0] == "number"
    assert KEYS["env.traffic_window_m"][0] == "pair"
    assert len(KEYS) >= 30


def _text(value) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    return str(value)


def _outside(low: float, high: float, open_low: bool, is_int: bool) -> list:
    """Values just outside the bounds, of the field's own type."""
    if is_int:
        return [int(low) - 1, int(high) + 1]
    below = low if open_low else math.nextafter(low, -math.inf)
    return [below, math.nextafter(high, math.inf), low - 1.0, high * 2 + 1]


HOSTILE = [
    math.nan,
    math.inf,
    -math.inf,
    1e300,
    -1e300,
    10**20,
    -(10**20),
    99999999999999999999,
    "1e13",
    "abc",
    "'twelve'",
    "[1,2]",
    "{a: 1}",
    "null",
]


@st.composite
def hostile_override(draw) -> tuple[str, str]:
    key = draw(st.sampled_from(sorted(KEYS)))
    kind, low, high, open_low, is_int = KEYS[key]
    hostile = [v for v in HOSTILE if not (kind == "pair" and v == "[1,2]")]  # a good pair
    bad = draw(st.sampled_from(hostile + _outside(low, high, open_low, is_int)))
    if is_int and kind == "number":
        bad = draw(st.sampled_from([bad, 1.5, 2.0**70, float(int(high) + 1)]))
    if kind == "pair":
        ok = low + (high - low) / 2
        bad = f"[{_text(bad)},{_text(ok)}]" if draw(st.booleans()) else _text(bad)
    if kind == "list" and bad not in ("null", "[1,2]"):
        bad = f"[1,{_text(bad)}]" if draw(st.booleans()) else _text(bad)
    if kind == "list" and bad == "[1,2]":  # two good seeds
        bad = "[1,1]"
    return key, _text(bad) if not isinstance(bad, str) else bad


def _run(monkeypatch, capsys, args: list[str]) -> tuple[int, list[str]]:
    monkeypatch.setattr(sys, "argv", ["lcbench-train", *args])
    with pytest.raises(SystemExit) as exit_:
        pipelines.train.main()
    return exit_.value.code, capsys.readouterr().err.strip().splitlines()


@settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(override=hostile_override())
def test_hostile_values_are_one_line_and_exit_2_before_the_store(
    override, monkeypatch, capsys, tmp_path
):
    key, value = override
    db = tmp_path / uuid.uuid4().hex / "mlflow.db"  # tmp_path is shared by the examples
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{db}")
    code, lines = _run(monkeypatch, capsys, [*BASE, f"{key}={value}"])
    assert code == 2, (key, value, lines)
    assert len(lines) == 1, (key, value, lines)
    assert lines[0].startswith("lcbench-train: error: ") and key in lines[0], (key, value, lines)
    assert not db.exists() and not db.parent.exists()


@pytest.mark.parametrize(
    ("override", "says"),
    [
        ("env.lap_length_m=inf", "env.lap_length_m=inf: must be finite"),
        ("env.traffic_density=nan", "env.traffic_density=nan: must be finite"),
        ("seed=99999999999999999999", "seed=99999999999999999999: must be in [0, 4294967295]"),
        ("env.traffic_density=1e9", "env.traffic_density=1000000000.0: must be in [0, 80]"),
        ("train.episodes=1e13", "train.episodes: Value '10000000000000.0' of type 'float'"),
        ("tracking.experiment=../../../../outside", "tracking.experiment='../../../../outside'"),
    ],
)
def test_the_values_of_the_issue(override, says, monkeypatch, capsys, tmp_path):
    db = tmp_path / "mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{db}")
    code, lines = _run(monkeypatch, capsys, [*BASE, override])
    assert code == 2 and len(lines) == 1 and says in lines[0], lines
    assert not db.exists()
