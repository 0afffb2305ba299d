"""Damaged checkpoints: the resume says which slot it used and why, never logs an episode twice,
and with no usable checkpoint refuses in one line unless `train.restart=true`.

A "killed" run is a real run trained to its end and then marked KILLED (what a kill after its
last checkpoint leaves), with a slot truncated the way an upload cut short leaves it."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch
from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.config import Config
from lcbench.names import CHECKPOINT_SLOTS, Q_NETWORK_ARTIFACT
from lcbench.stages import train_stage

KEYS = ("train/decisions", "train/return", "train/avg_speed_mph", "train/epsilon")


@pytest.fixture(autouse=True)
def _short_settle(monkeypatch):
    monkeypatch.setenv("LCBENCH_LEASE_SETTLE_S", "0.1")


@pytest.fixture(scope="module")
def _db(tmp_path_factory):
    uri = f"sqlite:///{tmp_path_factory.mktemp('ckpt') / 'mlflow.db'}"
    return uri, tracking.connect(uri)


@pytest.fixture
def store(_db, request):
    uri, client = _db
    name = "".join(c if c.isalnum() else "_" for c in request.node.name)[:90]
    return client, tracking.ensure_experiment(client, name, uri)


def small() -> Config:
    cfg = Config()
    cfg.method.name = "dqn"
    cfg.env.lap_length_m = 150.0
    cfg.agent.memory_size = 500
    cfg.train.episodes, cfg.train.checkpoint_every = 3, 1
    cfg.progress = False
    return cfg


def _killed_run(client: MlflowClient, exp_id: str, cfg: Config) -> str:
    """A run trained to episode 3 (slot0: episode 3, slot1: episode 2), then marked KILLED."""
    result = train_stage(cfg, client, exp_id, tracking.run_labels(cfg), progress=False)
    assert result.status == "finished"
    client.set_terminated(result.run_id, "KILLED")
    return result.run_id


def _damage(client: MlflowClient, run_id: str, artifact: str, tmp_path: Path) -> None:
    """Replace the artifact by its first half (a truncated upload)."""
    local = Path(client.download_artifacts(run_id, artifact, str(tmp_path)))
    data = local.read_bytes()
    local.write_bytes(data[: len(data) // 2])
    client.log_artifact(run_id, str(local), str(Path(artifact).parent))


def _steps(client: MlflowClient, run_id: str, key: str) -> list[int]:
    return sorted(m.step for m in client.get_metric_history(run_id, key))


def test_newest_slot_damaged_resumes_from_the_other_and_logs_nothing_twice(store, tmp_path, caplog):
    client, exp_id = store
    cfg = small()
    run_id = _killed_run(client, exp_id, cfg)
    before = {k: [(m.step, m.value) for m in client.get_metric_history(run_id, k)] for k in KEYS}
    _damage(client, run_id, CHECKPOINT_SLOTS[0], tmp_path)  # the newest: episode 3
    with caplog.at_level(logging.INFO, logger="lcbench"):
        result = train_stage(cfg, client, exp_id, tracking.run_labels(cfg), progress=False)
    assert result.status == "finished" and result.run_id == run_id
    lines = [r.getMessage() for r in caplog.records if "resuming train run" in r.getMessage()]
    assert len(lines) == 1
    assert lines[0].startswith(
        f"resuming train run {run_id} at episode 2 (seed 0) from checkpoints/slot1.pt"
        " (checkpoints/slot0.pt damaged (RuntimeError: PytorchStreamReader"
    )
    for key in KEYS:  # episode 2 was run again, and not logged again
        assert _steps(client, run_id, key) == [0, 1, 2], key
        after = [(m.step, m.value) for m in client.get_metric_history(run_id, key)]
        assert sorted(after) == sorted(before[key]), key
    assert client.get_run(run_id).info.status == "FINISHED"


def test_no_usable_checkpoint_is_refused_in_one_line(store, tmp_path):
    client, exp_id = store
    cfg = small()
    run_id = _killed_run(client, exp_id, cfg)
    for slot in CHECKPOINT_SLOTS:
        _damage(client, run_id, slot, tmp_path / Path(slot).stem)
    result = train_stage(cfg, client, exp_id, tracking.run_labels(cfg), progress=False)
    assert result.status == "not_started" and result.run_id == run_id
    assert "\n" not in result.reason
    assert result.reason.startswith(
        f"train run {run_id} has no usable checkpoint (checkpoints/slot0.pt damaged ("
    )
    assert "3 episodes logged" in result.reason and "train.restart=true" in result.reason
    assert client.get_run(run_id).info.status == "KILLED"  # left as it was
    for key in KEYS:
        assert _steps(client, run_id, key) == [0, 1, 2], key


def test_restart_marks_the_old_run_and_starts_a_new_one(store, tmp_path):
    client, exp_id = store
    cfg = small()
    old = _killed_run(client, exp_id, cfg)
    for slot in CHECKPOINT_SLOTS:
        _damage(client, old, slot, tmp_path / Path(slot).stem)
    cfg.train.restart = True
    assert tracking.config_hash(cfg) == tracking.config_hash(small())  # not hashed
    result = train_stage(cfg, client, exp_id, tracking.run_labels(cfg), progress=False)
    assert result.status == "finished" and result.run_id != old
    old_run = client.get_run(old)
    assert old_run.info.status == "FAILED"
    assert old_run.data.tags[tracking.RESTARTED_BY_TAG] == result.run_id
    for key in KEYS:
        assert _steps(client, result.run_id, key) == [0, 1, 2], key
        assert _steps(client, old, key) == [0, 1, 2], key  # the old run's history is kept


def test_a_truncated_q_network_is_damaged_not_a_security_refusal(store, tmp_path):
    client, exp_id = store
    run = tracking.start_run(client, exp_id, "q", {})
    run.save_q_network({"w": torch.arange(100)})
    _damage(client, run.run_id, Q_NETWORK_ARTIFACT, tmp_path)
    with pytest.raises(tracking.TrackingError) as err:
        tracking.load_q_network(client, run.run_id)
    message = str(err.value)
    assert message.startswith(f"run {run.run_id}: {Q_NETWORK_ARTIFACT} is damaged (")
    assert "weights only" not in message and "refusing" not in message
    run.finish()
