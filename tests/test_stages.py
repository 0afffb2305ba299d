"""The stages' contract with the store: what is found again, skipped, resumed or refused."""

from __future__ import annotations

import logging

import pytest

from lcbench import semantics, tracking
from lcbench.agents import network
from lcbench.config import Config
from lcbench.names import GIT_COMMIT_TAG
from lcbench.stages import train_stage
from lcbench.stages.train import train_stages


@pytest.fixture
def store(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    return client, tracking.ensure_experiment(client, "stages", uri)


def small(method: str = "dqn") -> Config:
    cfg = Config()
    cfg.method.name = method
    cfg.env.lap_length_m = 150.0
    cfg.agent.memory_size = 500
    cfg.train.episodes, cfg.train.checkpoint_every = 1, 1
    cfg.progress = False
    return cfg


def test_the_config_hash_carries_the_semantics_versions(monkeypatch):
    learned, baseline = small("dqn"), small("keep_lane")
    before = tracking.config_hash(learned), tracking.config_hash(baseline, "test")
    monkeypatch.setattr(semantics, "LEARNER", semantics.LEARNER + 1)
    assert tracking.config_hash(learned) != before[0]
    assert tracking.config_hash(baseline, "test") == before[1]  # no learner in a baseline
    monkeypatch.setattr(semantics, "ENV", semantics.ENV + 1)
    assert tracking.config_hash(baseline, "test") != before[1]
    tags = tracking.run_tags(learned, tracking.run_labels(learned), "train")
    assert tags["lcbench.semantics"] == f"env={semantics.ENV},learner={semantics.LEARNER}"


def test_a_finished_run_of_another_commit_is_reused_with_one_line(store, caplog):
    client, exp_id = store
    cfg = small()
    labels = tracking.run_labels(cfg)
    tags = {**tracking.run_tags(cfg, labels, "train"), GIT_COMMIT_TAG: "0123456789abcdef"}
    run = tracking.start_run(client, exp_id, "old", tags)
    run.finish()
    with caplog.at_level(logging.INFO, logger="lcbench"):
        result = train_stage(cfg, client, exp_id, labels, progress=False)
    assert result.status == "skipped" and result.run_id == run.run_id
    lines = [r.getMessage() for r in caplog.records if "made at commit" in r.getMessage()]
    assert len(lines) == 1 and "0123456789ab" in lines[0] and run.run_id in lines[0]


def test_a_run_of_other_semantics_is_not_reused(store, monkeypatch):
    client, exp_id = store
    cfg = small()
    labels = tracking.run_labels(cfg)
    old = tracking.start_run(client, exp_id, "old", tracking.run_tags(cfg, labels, "train"))
    old.finish()
    monkeypatch.setattr(semantics, "LEARNER", semantics.LEARNER + 1)
    result = train_stage(cfg, client, exp_id, labels, progress=False)
    assert result.status == "finished" and result.run_id != old.run_id


def test_a_dqn_run_of_a_world_of_filter_only_options_is_the_default_worlds_run(store):
    """world=gap_rule for DQN: trained once, under the default world's label; the gap rule's
    run is found, not computed again. With the filter on, the gap rule is a run of its own."""
    client, exp_id = store
    cfg = small()
    first = train_stage(cfg, client, exp_id, tracking.run_labels(cfg), progress=False)
    gap = small()
    gap.world_name, gap.experiment_name, gap.env.rules.check = "gap_rule", "one_at_a_time", "gap"
    again = train_stage(gap, client, exp_id, tracking.run_labels(gap), progress=False)
    assert first.status == "finished" and (again.status, again.run_id) == ("skipped", first.run_id)
    gap.method.name, gap.env.rules.enabled = "rule_dqn", True
    own = train_stage(gap, client, exp_id, tracking.run_labels(gap), progress=False)
    assert own.status == "finished" and own.run_id != first.run_id


def test_bfloat16_training_on_a_cpu_without_its_units_says_so_once(store, monkeypatch, caplog):
    client, exp_id = store
    monkeypatch.setattr(network, "native_bfloat16", lambda device="cpu": False)
    cfg = small()
    cfg.agent.precision = "bfloat16"
    with caplog.at_level(logging.WARNING, logger="lcbench"):
        result = train_stage(cfg, client, exp_id, tracking.run_labels(cfg), progress=False)
    assert result.status == "finished"
    lines = [r.getMessage() for r in caplog.records if "bfloat16 units" in r.getMessage()]
    assert lines == [network.precision_warning("bfloat16", "cpu")]


def test_sumo_seeds_trained_one_after_another_say_it_once(store, monkeypatch, caplog):
    client, exp_id = store
    monkeypatch.setattr(network, "native_bfloat16", lambda device="cpu": False)
    cfgs = []
    for seed in (0, 1):
        cfg = small()
        cfg.env.traffic_core, cfg.agent.precision, cfg.seed = "sumo", "bfloat16", seed
        cfgs.append(cfg)
    labels = [tracking.run_labels(c) for c in cfgs]
    with caplog.at_level(logging.WARNING, logger="lcbench"):
        results = train_stages(cfgs, client, exp_id, labels, progress=False)
    assert [r.status for r in results] == ["finished", "finished"]
    lines = [r.getMessage() for r in caplog.records if "bfloat16 units" in r.getMessage()]
    assert lines == [network.precision_warning("bfloat16", "cpu")]
