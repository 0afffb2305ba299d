"""Parallel jobs into one SQLite store: the schema and experiment are made once before the jobs
start, and a write lock held longer than SQLite's busy timeout loses nothing.

No wall time is asserted: a timeout per test guards against a hang."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from conftest import REPO
from hydra import compose, initialize_config_dir
from mlflow.tracking import MlflowClient

from lcbench import tracking
from pipelines._common import CONF_DIR, PrepareTracking

TRAIN_KEYS = [
    "train/avg_speed_mph",
    "train/lane_changes",
    "train/collisions",
    "train/return",
    "train/epsilon",
    "train/rule_vetoes",
    "train/decisions",
    "train/chain_collisions",
    "train/distance_m",
]
TEST_KEYS = ["test/avg_speed_mph", "test/lane_changes", "test/collisions", "test/return"]
MLFLOW_BUSY_TIMEOUT_S = 20  # MLflow sets `PRAGMA busy_timeout = 20000` on every SQLite session


@pytest.mark.filterwarnings("ignore:(?s).*is validated against ConfigStore schema")
def test_the_sweep_callback_creates_schema_and_experiment_before_any_job(tmp_path):
    db = tmp_path / "store" / "mlflow.db"
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[f"tracking.uri=sqlite:///{db}", f"hydra.sweep.dir={tmp_path / 'sweep'}"],
            return_hydra_config=True,
        )
    try:
        PrepareTracking().on_multirun_start(config=cfg)
    finally:
        if PrepareTracking.progress is not None:  # the sweep's progress lines stop polling
            PrepareTracking.progress.stop()
        PrepareTracking.sweep_dir = PrepareTracking.parent = PrepareTracking.progress = None
    with sqlite3.connect(db) as con:
        tables = {row[0] for row in con.execute("select name from sqlite_master")}
        names = [row[0] for row in con.execute("select name from experiments")]
    assert {"experiments", "runs", "metrics", "alembic_version"} <= tables
    assert names.count("lcbench") == 1
    # what every job then does, all at once: they find the experiment, none creates another
    uri = f"sqlite:///{db}"
    with ThreadPoolExecutor(4) as pool:
        ids = set(pool.map(lambda _: tracking.prepare_store(uri, "lcbench"), range(4)))
    assert len(ids) == 1
    with sqlite3.connect(db) as con:
        assert con.execute("select count(*) from experiments where name='lcbench'").fetchone() == (
            1,
        )


def _hold_write_lock(db, first_metric: threading.Event, held: dict) -> None:
    """Once the jobs are logging, take SQLite's exclusive lock for longer than MLflow waits."""
    first_metric.wait(300)
    con = sqlite3.connect(db, timeout=60, isolation_level=None)
    con.execute("BEGIN EXCLUSIVE")
    held["from"] = time.time()
    time.sleep(MLFLOW_BUSY_TIMEOUT_S + 2)
    held["to"] = time.time()
    con.execute("COMMIT")
    con.close()


def _count(db, key: str) -> int:
    try:
        with sqlite3.connect(db, timeout=0.5) as con:
            return con.execute("select count(*) from metrics where key=?", (key,)).fetchone()[0]
    except sqlite3.Error:
        return 0


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_four_parallel_runs_into_one_store_lose_nothing_under_a_write_lock(tmp_path, spawn):
    db = tmp_path / "mlflow.db"
    sweep = tmp_path / "sweep"
    episodes = 3
    proc = spawn(
        [
            sys.executable,
            "-m",
            "pipelines.train",
            "--multirun",
            "method=dqn",
            "seed=0,1,2,3",
            "env=smoke",
            "agent=dqn_fast",
            f"train.episodes={episodes}",
            "train.checkpoint_every=1",
            "test.episodes=1",
            "progress=false",
            "hydra/launcher=joblib",
            "hydra.launcher.n_jobs=2",
            f"tracking.uri=sqlite:///{db}",
            f"hydra.sweep.dir={sweep}",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    first_metric, held = threading.Event(), {}
    locker = threading.Thread(target=_hold_write_lock, args=(db, first_metric, held), daemon=True)
    locker.start()
    while _count(db, "train/decisions") == 0 and proc.poll() is None:
        time.sleep(0.05)
    first_metric.set()
    stdout, stderr = proc.communicate()
    locker.join()
    assert proc.returncode == 0, stderr[-3000:]
    assert "all 4 points finished" in stdout

    # the store and the experiment were ready before Hydra launched a job
    ready = stdout.index("tracking store ready before the jobs start")
    assert ready < stdout.index("Launching jobs")
    client = MlflowClient(tracking_uri=f"sqlite:///{db}")
    (exp,) = [e for e in client.search_experiments() if e.name == "lcbench"]
    runs = client.search_runs([exp.experiment_id], "tags.`lcbench.stage` != 'sweep'")
    assert exp.creation_time <= min(r.info.start_time for r in runs)

    # every run, every episode, once
    by = {(r.data.tags["lcbench.seed"], r.data.tags["lcbench.stage"]): r for r in runs}
    assert sorted(by) == [(str(s), stage) for s in range(4) for stage in ("test", "train")]
    for (seed, stage), run in by.items():
        assert run.info.status == "FINISHED", (seed, stage)
        keys, n = (TRAIN_KEYS, episodes) if stage == "train" else (TEST_KEYS, 1)
        for key in keys:
            steps = sorted(m.step for m in client.get_metric_history(run.info.run_id, key))
            assert steps == list(range(n)), (seed, stage, key)

    # MLflow says "database is locked" only once its own 20 s busy timeout ran out: a job that
    # logged a retry met the lock for longer than that, and lcbench's retry carried it through
    logs = "".join(p.read_text() for p in sweep.rglob("train.log"))
    assert "tracking store busy (database is locked); retry 1" in logs
    # and the lock fell inside the sweep: jobs were still writing after it was released
    assert max(r.info.end_time for r in runs) > held["to"] * 1000
