"""The pipeline against a real `mlflow server` on 127.0.0.1: the smoke sweep over HTTP and the
report reading it back; a server down at the start; a server lost mid-run and restarted.

No wall time is asserted ("noticed within seconds" is what the short MLflow HTTP retries are
for): pytest-timeout marks and subprocess timeouts only guard against a hang."""

from __future__ import annotations

import contextlib
import csv
import os
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import pytest
from conftest import REPO, SHORT_HTTP_RETRIES, free_port
from mlflow.tracking import MlflowClient

from lcbench import tracking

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


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_smoke_pipeline_over_http_and_the_report_reads_it_back(
    mlflow_server, run_pipeline, tmp_path
):
    env = {"MLFLOW_TRACKING_URI": mlflow_server.url, **SHORT_HTTP_RETRIES}  # as a team would
    proc = run_pipeline(
        "pipelines.train",
        "--multirun",
        "experiment=smoke",
        "method=dqn,rule_dqn",
        "seed=0",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "all 2 points finished" in proc.stdout

    client = MlflowClient(tracking_uri=mlflow_server.url)
    exp = client.get_experiment_by_name("lcbench")
    runs = client.search_runs([exp.experiment_id], "tags.`lcbench.stage` != 'sweep'")
    by = {(r.data.tags["lcbench.method"], r.data.tags["lcbench.stage"]): r for r in runs}
    (sweep,) = client.search_runs([exp.experiment_id], "tags.`lcbench.stage` = 'sweep'")
    assert {r.data.tags["mlflow.parentRunId"] for r in runs} == {sweep.info.run_id}
    assert sorted(by) == [
        ("dqn", "test"),
        ("dqn", "train"),
        ("rule_dqn", "test"),
        ("rule_dqn", "train"),
    ]
    for (method, stage), run in by.items():
        assert run.info.status == "FINISHED"
        for key in TRAIN_KEYS if stage == "train" else TEST_KEYS:
            steps = [m.step for m in client.get_metric_history(run.info.run_id, key)]
            assert steps == [0, 1], (method, stage, key)
    # checkpoints went through the server's artifact proxy into its artifact store: both slots
    # of each train run (2 episodes, a checkpoint after each)
    for method in ("dqn", "rule_dqn"):
        rid = by[(method, "train")].info.run_id
        listed = {a.path for a in client.list_artifacts(rid, "checkpoints")}
        assert listed == {"checkpoints/slot0.pt", "checkpoints/slot1.pt"}, method
        stored = {p.name for p in mlflow_server.artifacts.rglob(f"{rid}/**/checkpoints/*.pt")}
        assert stored == {"slot0.pt", "slot1.pt"}, method

    out = tmp_path / "report"
    proc = run_pipeline(
        "pipelines.report",
        f"tracking_uri={mlflow_server.url}",
        "experiment_name=smoke",
        f"out_dir={out}",
        "gif.enabled=false",
        "bootstrap.n_resamples=200",
        env=SHORT_HTTP_RETRIES,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    with (out / "paper_table.csv").open() as f:
        rows = {row["method"]: row for row in csv.DictReader(f)}
    for method in ("dqn", "rule_dqn"):
        speed = by[(method, "test")].data.metrics["test/mean_avg_speed_mph"]
        assert float(rows[method]["avg_speed_mph"]) == pytest.approx(speed, rel=1e-6)
    assert "logged to MLflow run" in proc.stdout and mlflow_server.url in proc.stdout


@pytest.mark.slow
def test_server_down_at_sweep_start_is_one_line_before_any_job(run_pipeline, tmp_path):
    url = f"http://127.0.0.1:{free_port()}"  # nobody listens there
    sweep = tmp_path / "sweep"
    proc = run_pipeline(
        "pipelines.train",
        "--multirun",
        "method=keep_lane,rules_only",
        "env=smoke",
        f"hydra.sweep.dir={sweep}",
        env={"MLFLOW_TRACKING_URI": url, **SHORT_HTTP_RETRIES},
        timeout=300,  # a hang guard
    )
    assert proc.returncode == 2
    lines = _lines(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("lcbench-train: error: tracking server")
    assert url in lines[0] and "is not reachable" in lines[0]
    assert "Launching" not in proc.stdout and not sweep.exists()  # no job, no simulation


def _logged(db, experiment: str, key: str = "train/decisions") -> int:
    """Episodes of `experiment` the server has stored, read from its SQLite file directly."""
    query = (
        "select count(*) from metrics m join runs r on m.run_uuid = r.run_uuid"
        " join experiments e on r.experiment_id = e.experiment_id"
        " where m.key = ? and e.name = ?"
    )
    try:
        with sqlite3.connect(db, timeout=1) as con:
            return con.execute(query, (key, experiment)).fetchone()[0]
    except sqlite3.Error:
        return 0


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_server_lost_mid_run_then_the_same_command_completes_the_run(
    mlflow_server, spawn, tmp_path
):
    episodes = 8
    command = [
        sys.executable,
        "-m",
        "pipelines.train",
        "method=dqn",
        "seed=1",
        "env=smoke",
        "env.lap_length_m=600",
        "agent=dqn_fast",
        f"train.episodes={episodes}",
        "train.checkpoint_every=2",
        "train.test_after=false",
        "progress=false",
        "tracking.experiment=lost",
        f"tracking.uri={mlflow_server.url}",
        f"hydra.run.dir={tmp_path / 'out'}",
    ]
    env = {**os.environ, **SHORT_HTTP_RETRIES}
    proc = spawn(
        command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    while _logged(mlflow_server.db, "lost") < 2:  # the first checkpoint and its episodes stored
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    mlflow_server.kill()
    _, stderr = proc.communicate(timeout=600)  # a hang guard: it must notice, not wait forever
    assert proc.returncode == 2, stderr[-3000:]
    last = _lines(stderr)[-1]
    assert last.startswith("lcbench-train: error: lost the tracking store after episode"), last
    assert "stopped answering" in last and "rerun the same command to resume" in last

    mlflow_server.start()  # same port, same backend store and artifact root
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    client = MlflowClient(tracking_uri=mlflow_server.url)
    runs = client.search_runs([client.get_experiment_by_name("lost").experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    run_id = runs[0].info.run_id
    assert f"resuming train run {run_id} at episode" in done.stdout + done.stderr
    for key in TRAIN_KEYS:  # every episode exactly once
        steps = sorted(m.step for m in client.get_metric_history(run_id, key))
        assert steps == list(range(episodes)), key


@pytest.mark.timeout(120)  # a hang guard
def test_a_lost_server_is_not_mistaken_for_a_run_without_checkpoint(monkeypatch):
    """Resuming while the server is away must stop, not start the run over (which would log
    its episodes twice)."""
    for key, value in {**SHORT_HTTP_RETRIES, "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0"}.items():
        monkeypatch.setenv(key, value)
    url = f"http://127.0.0.1:{free_port()}"
    run = tracking.Run(MlflowClient(tracking_uri=url), "0" * 32)
    with pytest.raises(tracking.TrackingLost, match=rf"stopped answering \({url}: "):
        run.load_checkpoint()
    with pytest.raises(tracking.TrackingLost, match=rf"stopped answering \({url}: "):
        run.log_summary({"x": 1.0})


@contextlib.contextmanager
def _server_dying_mid_response(body_bytes: int):
    """A server on 127.0.0.1 that answers every request with a 200 whose body it cuts off
    after `body_bytes` bytes, as a tracking server killed while it sends a response does
    (CI, 2026-12-24: the run's message then lacked "stopped answering")."""
    listener = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            with conn:
                conn.recv(65536)
                header = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                conn.sendall(header + b"Content-Length: 100\r\n\r\n" + b'{"run": {}}'[:body_bytes])

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{listener.getsockname()[1]}"
    finally:
        stop.set()
        listener.close()
        thread.join(timeout=10)


@pytest.mark.timeout(120)  # a hang guard
@pytest.mark.parametrize("body_bytes", [0, 6])
def test_a_server_that_dies_mid_response_is_a_lost_server(monkeypatch, body_bytes):
    for key, value in SHORT_HTTP_RETRIES.items():
        monkeypatch.setenv(key, value)
    with _server_dying_mid_response(body_bytes) as url:
        run = tracking.Run(MlflowClient(tracking_uri=url), "0" * 32)
        with pytest.raises(tracking.TrackingLost, match=rf"stopped answering \({url}: "):
            run.log_summary({"x": 1.0})
        with pytest.raises(tracking.TrackingLost, match=rf"stopped answering \({url}: "):
            run.load_checkpoint()
