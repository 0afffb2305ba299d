"""lcbench.tracking against a real MLflow SQLite store in a temp dir."""

from __future__ import annotations

import socket
import time

import pytest
import torch

from lcbench import tracking
from lcbench.config import Config


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    uri = f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"
    client = tracking.connect(uri)
    return uri, client, tracking.ensure_experiment(client, "unit", uri)


def _cfg() -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.structured(Config))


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
    changed["tracking"]["uri"] = "sqlite:////elsewhere.db"
    changed["progress"] = False
    changed["experiment_name"] = "paper_table"
    changed["test"]["episodes"] = 3
    assert tracking.config_hash(changed) == base
    assert tracking.config_hash(changed, "test") != tracking.config_hash(cfg, "test")
    changed["seed"] = 1
    assert tracking.config_hash(changed) != base


def test_flatten_and_tags():
    cfg = _cfg()
    flat = tracking.flatten(cfg)
    assert flat["agent.lr"] == "0.00025" and flat["env.rules.enabled"] == "False"
    assert flat["env.traffic_window_m"].startswith("[")
    labels = tracking.run_labels(cfg, "udacity")
    tags = tracking.run_tags(cfg, labels, "test", train_run_id="abc")
    for key in ("method", "reward", "rules", "seed", "stage", "env", "experiment", "config_hash"):
        assert f"lcbench.{key}" in tags
    assert tags["lcbench.train_run_id"] == "abc" and tags["lcbench.rules"] == "off"
    assert tags["lcbench.git_dirty"] in ("true", "false")
    assert tags["lcbench.version.torchrl"].startswith("0.")
    assert tracking.run_name(labels, "train") == "dqn-paper-rules_off-s0-train"


def test_run_logs_batched_episodes_params_and_finds_itself(store):
    _, client, exp_id = store
    cfg = _cfg()
    tags = tracking.run_tags(cfg, tracking.run_labels(cfg), "train")
    run = tracking.start_run(client, exp_id, "r", tags)
    run.log_config(cfg)
    run.log_config(cfg)  # a resumed run may log its (identical) config again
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


def test_retry_backs_off_while_database_is_locked():
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise RuntimeError("(sqlite3.OperationalError) database is locked")
        return "ok"

    assert tracking.retry(flaky) == "ok" and len(calls) == 3
    with pytest.raises(ValueError):
        tracking.retry(lambda: (_ for _ in ()).throw(ValueError("other")))


def test_unreachable_server_fails_fast():
    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(tracking.TrackingError, match="not reachable"):
        tracking.connect(f"http://127.0.0.1:{port}")
    assert time.perf_counter() - t0 < 10


@pytest.mark.parametrize("uri", ["foo://bar", "sqlite:////proc/no/such/dir/mlflow.db"])
def test_unusable_store_is_a_tracking_error(uri):
    with pytest.raises(tracking.TrackingError, match="is not usable"):
        tracking.connect(uri)
