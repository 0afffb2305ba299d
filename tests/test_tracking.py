"""lcbench.tracking against a real MLflow SQLite store in a temp dir."""

from __future__ import annotations

import dataclasses
import json
import socket
import subprocess

import mlflow
import pytest
import torch
import torchrl

from lcbench import tracking
from lcbench.config import Config
from lcbench.tracking import identity
from lcbench.tracking import store as store_module


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    uri = f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"
    client = tracking.connect(uri)
    return uri, client, tracking.ensure_experiment(client, "unit", uri)


def _cfg() -> Config:
    return Config()


def test_tracking_uri_resolution(monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking.resolve_tracking_uri() == f"sqlite:///{tracking.PROJECT_DIR / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert tracking.resolve_tracking_uri() == "http://127.0.0.1:5000"
    assert tracking.resolve_tracking_uri("sqlite:////tmp/x.db") == "sqlite:////tmp/x.db"


def test_experiment_is_created_once(store):
    uri, client, exp_id = store
    assert tracking.ensure_experiment(client, "unit", uri) == exp_id
    location = client.get_experiment(exp_id).artifact_location
    assert location.endswith("mlartifacts/unit")


def test_config_hash_ignores_bookkeeping_keys():
    cfg = _cfg()
    base = tracking.config_hash(cfg)
    changed = _cfg()
    changed.tracking.uri = "sqlite:////elsewhere.db"
    changed.progress = False
    changed.experiment_name = "paper_table"
    changed.test.episodes = 3
    assert tracking.config_hash(changed) == base
    assert tracking.config_hash(changed, "test") != tracking.config_hash(cfg, "test")
    changed.seed = 1
    assert tracking.config_hash(changed) != base


def test_flatten_and_tags():
    cfg = _cfg()
    flat = tracking.flatten(dataclasses.asdict(cfg))
    assert flat["agent.lr"] == "0.00025" and flat["env.rules.enabled"] == "False"
    window = cfg.env.traffic_window_m
    assert isinstance(window, list) and json.loads(flat["env.traffic_window_m"]) == window
    labels = tracking.run_labels(cfg, "udacity")
    tags = tracking.run_tags(cfg, labels, "test", train_run_id="abc")
    for key in ("method", "reward", "rules", "seed", "stage", "env", "experiment", "config_hash"):
        assert f"lcbench.{key}" in tags
    assert tags["lcbench.train_run_id"] == "abc" and tags["lcbench.rules"] == "off"
    assert tags["lcbench.version.torchrl"] == torchrl.__version__
    assert tags["lcbench.version.torch"] == torch.__version__
    assert tags["lcbench.version.mlflow"] == mlflow.__version__
    assert tracking.run_name(labels, "train") == "dqn-paper-rules_off-s0-train"


def test_provenance_tags_are_the_commit_and_whether_tracked_files_changed(tmp_path, monkeypatch):
    """Read from git in a checkout of our own: the commit, then dirty only once a tracked file
    changes (an untracked file does not count); outside any checkout, an unknown commit."""
    repo = tmp_path / "repo"
    repo.mkdir()

    def git(*args: str) -> str:
        ident = ["-c", "user.name=lcbench", "-c", "user.email=lcbench@example.org"]
        done = subprocess.run(
            ["git", *ident, *args], cwd=repo, check=True, capture_output=True, text=True
        )
        return done.stdout.strip()

    git("init", "-q")
    (repo / "code.py").write_text("x = 1\n")
    git("add", "code.py")
    git("commit", "-q", "-m", "one")
    monkeypatch.setattr(identity, "PROJECT_DIR", repo)
    tags = tracking.provenance_tags()
    head = git("rev-parse", "HEAD")
    assert tags["lcbench.git_commit"] == head and tags["mlflow.source.git.commit"] == head
    assert tags["lcbench.git_dirty"] == "false"
    (repo / "notes.txt").write_text("untracked")
    assert tracking.provenance_tags()["lcbench.git_dirty"] == "false"
    (repo / "code.py").write_text("x = 2\n")
    assert tracking.provenance_tags()["lcbench.git_dirty"] == "true"
    git("commit", "-q", "-am", "two")
    tags = tracking.provenance_tags()
    assert tags["lcbench.git_commit"] == git("rev-parse", "HEAD") != head
    assert tags["lcbench.git_dirty"] == "false"

    plain = tmp_path / "plain"
    plain.mkdir()
    monkeypatch.setattr(identity, "PROJECT_DIR", plain)
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    tags = tracking.provenance_tags()
    assert tags["lcbench.git_commit"] == "unknown" and tags["lcbench.git_dirty"] == "false"


def test_run_logs_batched_episodes_params_and_finds_itself(store):
    _, client, exp_id = store
    cfg = _cfg()
    tags = tracking.run_tags(cfg, tracking.run_labels(cfg), "train")
    run = tracking.start_run(client, exp_id, "r", tags)
    run.log_config(dataclasses.asdict(cfg))
    run.log_config(dataclasses.asdict(cfg))  # a resumed run may log its (identical) config again
    records = [{"episode": e, "a": e * 1.5, "b": float("nan")} for e in range(700)]
    run.log_episodes(records, "train", ["a", "b"])  # 700 metrics: needs no split, NaN skipped
    run.log_episodes([{"episode": 700 + e, "a": 1.0, "b": 2.0} for e in range(600)], "train", "ab")
    history = client.get_metric_history(run.run_id, "train/a")
    assert sorted(m.step for m in history) == list(range(1300))
    assert run.logged_steps("train/b") == set(range(700, 1300))
    data = client.get_run(run.run_id).data
    assert data.params["agent.gamma"] == "0.9"
    assert "config.yaml" in [a.path for a in client.list_artifacts(run.run_id)]
    identity = {"lcbench.config_hash": tags["lcbench.config_hash"], "lcbench.stage": "train"}
    assert tracking.find_run(client, exp_id, identity).info.run_id == run.run_id
    run.finish()
    assert client.get_run(run.run_id).info.status == "FINISHED"


def test_checkpoint_slots_survive_a_truncated_upload(store, tmp_path):
    _, client, exp_id = store
    run = tracking.start_run(client, exp_id, "ck", {"x": "1"})
    assert run.load_checkpoint() is None
    run.save_checkpoint({"episode": 2, "w": torch.arange(3)}, {"q": torch.ones(2)})
    run.save_checkpoint({"episode": 4, "w": torch.arange(4)})
    assert run.load_checkpoint()["episode"] == 4
    # a kill in the middle of writing slot 0 (episode 6) leaves a truncated file there
    broken = tmp_path / "slot0.pt"
    broken.write_bytes(b"\x80\x02trunc")
    client.log_artifact(run.run_id, str(broken), "checkpoints")
    again = tracking.resume_run(client, run.run_id)
    state = again.load_checkpoint()
    assert state["episode"] == 4 and torch.equal(state["w"], torch.arange(4))
    again.save_checkpoint({"episode": 6})  # goes to the broken slot, not over episode 4
    assert again.load_checkpoint()["episode"] == 6
    assert torch.equal(tracking.load_q_network(client, run.run_id)["q"], torch.ones(2))
    run.finish()


def test_missing_q_network_is_a_clear_error(store):
    _, client, exp_id = store
    run = tracking.start_run(client, exp_id, "empty", {})
    with pytest.raises(tracking.TrackingError, match="has no checkpoint"):
        tracking.load_q_network(client, run.run_id)
    run.finish()


def test_retry_backs_off_while_database_is_locked(monkeypatch):
    """Pauses double from 0.1 s up to 5 s (jitter fixed at its middle, x1), the last attempt's
    error is raised, and any other error is raised at once."""
    pauses: list[float] = []
    monkeypatch.setattr(store_module.time, "sleep", pauses.append)
    monkeypatch.setattr(store_module.random, "random", lambda: 0.5)
    calls = []

    def locked_until(n: int):
        def call():
            calls.append(1)
            if len(calls) < n:
                raise RuntimeError("(sqlite3.OperationalError) database is locked")
            return "ok"

        return call

    assert tracking.retry(locked_until(4)) == "ok" and len(calls) == 4
    assert pauses == pytest.approx([0.1, 0.2, 0.4])

    calls.clear()
    pauses.clear()
    with pytest.raises(RuntimeError, match="database is locked"):
        tracking.retry(locked_until(100), attempts=8)
    assert len(calls) == 8
    assert pauses == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 5.0])

    calls.clear()
    pauses.clear()

    def other():
        calls.append(1)
        raise ValueError("other")

    with pytest.raises(ValueError, match="other"):
        tracking.retry(other)
    assert len(calls) == 1 and pauses == []


@pytest.mark.timeout(60)  # a hang guard; how fast it fails is `make bench` country, not a test's
def test_unreachable_server_fails_fast():
    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(tracking.TrackingError, match=f"http://127.0.0.1:{port} is not reachable"):
        tracking.connect(f"http://127.0.0.1:{port}")


@pytest.mark.parametrize("uri", ["foo://bar", "sqlite:////proc/no/such/dir/mlflow.db"])
def test_unusable_store_is_a_tracking_error(uri):
    with pytest.raises(tracking.TrackingError, match="is not usable"):
        tracking.connect(uri)
