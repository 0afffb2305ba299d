"""Kill -9 a training run and start it again: it resumes inside the same MLflow run, and its
logged history equals that of a run that was never interrupted (which also shows that the same
config and seed repeat exactly)."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow
EPISODES = 8
KEYS = [
    "train/avg_speed_mph",
    "train/lane_changes",
    "train/collisions",
    "train/return",
    "train/epsilon",
    "train/rule_vetoes",
    "train/decisions",
    "train/loss",
    "train/updates",
]


def _command(store: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "pipelines.train",
        "method=rule_dqn",
        "seed=1",
        "env=smoke",
        "env.lap_length_m=600",
        "agent=dqn_fast",
        f"train.episodes={EPISODES}",
        "train.checkpoint_every=2",
        "train.test_after=false",
        "progress=false",
        f"tracking.uri=sqlite:///{store / 'mlflow.db'}",
        f"hydra.run.dir={store / 'out'}",
    ]


def _logged_episodes(db: Path) -> int:
    try:
        with sqlite3.connect(db, timeout=1) as con:
            row = con.execute("select count(*) from metrics where key='train/decisions'").fetchone()
            return row[0]
    except sqlite3.Error:
        return 0


def _history(store: Path) -> tuple[str, str, dict]:
    client = MlflowClient(tracking_uri=f"sqlite:///{store / 'mlflow.db'}")
    exp = client.get_experiment_by_name("lcbench")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 1
    run = runs[0]
    history = {
        key: sorted((m.step, m.value) for m in client.get_metric_history(run.info.run_id, key))
        for key in KEYS
    }
    return run.info.run_id, run.info.status, history


def test_killed_run_resumes_to_the_uninterrupted_history(tmp_path):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    straight.mkdir()
    killed.mkdir()
    subprocess.run(_command(straight), cwd=REPO, check=True, capture_output=True, timeout=600)
    _, status, expected = _history(straight)
    assert status == "FINISHED"
    assert [s for s, _ in expected["train/decisions"]] == list(range(EPISODES))

    run_id = None
    for logged_before_kill, delay in ((2, 0.3), (4, 0.05)):  # killed twice, at different points
        proc = subprocess.Popen(
            _command(killed), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 300
        while _logged_episodes(killed / "mlflow.db") < logged_before_kill:
            assert proc.poll() is None, "run ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(delay)  # mid-episode, maybe inside a checkpoint upload
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        killed_id, status, partial = _history(killed)
        assert status == "RUNNING"  # kill -9 leaves no chance to close the run
        assert run_id in (None, killed_id)
        run_id = killed_id
        assert len(partial["train/decisions"]) < EPISODES
        for key, values in partial.items():  # what is logged is already the final history
            assert values == expected[key][: len(values)], key

    subprocess.run(_command(killed), cwd=REPO, check=True, capture_output=True, timeout=600)
    resumed_id, status, history = _history(killed)
    assert (resumed_id, status) == (run_id, "FINISHED")
    assert history == expected  # nothing missing, nothing duplicated, same values
    # its cost: one perf/* per segment (the killed ones up to their last checkpoint, logged by
    # the segment after them), whose decisions add up to the run's, as the straight run's one
    decisions = sum(v for _, v in expected["train/decisions"])
    assert _segments(straight, "perf/decisions") == {0: decisions}
    segments = _segments(killed, "perf/decisions")
    assert len(segments) >= 2 and min(segments) == 0
    assert sum(segments.values()) == decisions
    assert all(v > 0 for v in _segments(killed, "perf/seconds").values())


def _segments(store: Path, key: str) -> dict[int, float]:
    """The run's `key` by step (the first episode of each training segment)."""
    client = MlflowClient(tracking_uri=f"sqlite:///{store / 'mlflow.db'}")
    run_id, _, _ = _history(store)
    return {m.step: m.value for m in client.get_metric_history(run_id, key)}
