"""A policy tested in another traffic core than it trained in (`test.traffic_core`): the key's
hash, its refusals, and the test stage against a real SQLite store (a policy trained on the fast
core, tested in SUMO's traffic)."""

from __future__ import annotations

import dataclasses

import pytest
from hydra import compose, initialize_config_dir

from lcbench import tracking
from lcbench.agents.evaluate import run_episodes
from lcbench.agents.policies import BASELINES
from lcbench.config import Config, ConfigError, env_under_test, transfer_core, validate
from lcbench.stages import evaluate_stage, train_stage
from lcbench.stages.policy import policy_factory
from lcbench.stages.register import register_policy
from lcbench.tracking import identity
from pipelines._common import CONF_DIR, to_config

pytestmark = pytest.mark.filterwarnings("ignore:(?s).*is validated against ConfigStore schema")


def small(method: str = "dqn") -> Config:
    cfg = Config()
    cfg.method.name = method
    cfg.env.lap_length_m = 150.0
    cfg.agent.memory_size = 500
    cfg.train.episodes, cfg.train.checkpoint_every = 1, 1
    cfg.test.episodes = 2
    cfg.progress = False
    return cfg


def _without_the_key(monkeypatch):
    """config_hash as it was before test.traffic_core existed."""
    real = identity.as_dict

    def before(c):
        values = real(c)
        del values["test"]["traffic_core"]
        return values

    monkeypatch.setattr(identity, "as_dict", before)


@pytest.mark.parametrize(
    "overrides",
    [
        ["method=dqn"],
        ["experiment=paper_table", "method=rule_dqn", "seed=3"],
        ["method=keep_lane", "test.episodes=5"],
        ["world=sumo", "method=rule_dqn", "seed=2"],
        ["experiment=smoke_claims", "world=original_code", "method=dqn"],
    ],
)
def test_a_test_in_the_training_core_hashes_as_before_the_key_existed(monkeypatch, overrides):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = to_config(compose("config", overrides=overrides))
    unset = tracking.config_hash(cfg), tracking.config_hash(cfg, "test")
    cfg.test.traffic_core = cfg.env.traffic_core  # the training core, written out
    assert transfer_core(cfg) is None and env_under_test(cfg) == cfg.env
    assert (tracking.config_hash(cfg), tracking.config_hash(cfg, "test")) == unset
    other = "fast" if cfg.env.traffic_core == "sumo" else "sumo"
    cfg.test.traffic_core = other  # a transfer test: another test run, the same train run
    assert transfer_core(cfg) == other and env_under_test(cfg).traffic_core == other
    assert tracking.config_hash(cfg) == unset[0]
    assert tracking.config_hash(cfg, "test") != unset[1]
    cfg.test.traffic_core = None
    _without_the_key(monkeypatch)
    assert (tracking.config_hash(cfg), tracking.config_hash(cfg, "test")) == unset


def test_the_transfer_experiment_finds_the_paper_table_and_claims_train_runs():
    def hashes(*overrides):
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            cfg = to_config(compose("config", overrides=list(overrides)))
        return tracking.config_hash(cfg), tracking.config_hash(cfg, "test")

    for method in ("dqn", "rule_dqn"):
        paper = hashes("experiment=paper_table", f"method={method}", "seed=4")
        claims = hashes("experiment=claims", "world=sumo", f"method={method}", "seed=4")
        point = ("experiment=transfer", f"method={method}", "seed=4")
        to_sumo = hashes(*point, "transfer=to_sumo")
        assert to_sumo[0] == paper[0] and to_sumo[1] != paper[1]
        from_sumo = hashes(*point, "transfer=from_sumo")
        assert from_sumo[0] == claims[0] and from_sumo[1] not in (claims[1], to_sumo[1])
        # the test in the training core, written out, is those sweeps' own test run
        assert hashes(*point, "transfer=to_sumo", "test.traffic_core=fast") == paper
        assert hashes(*point, "transfer=from_sumo", "test.traffic_core=null") == claims


def test_a_core_the_world_cannot_run_is_refused_in_one_line():
    cfg = small()
    cfg.test.traffic_core = "nope"
    with pytest.raises(ConfigError, match=r"^test.traffic_core='nope': expected null or one of"):
        validate(cfg)
    cfg.test.traffic_core = "sumo"
    cfg.env.traffic_sees_ego = False  # the no_yield world: the fast core only
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    assert str(err.value) == (
        "test.traffic_core='sumo': env.traffic_sees_ego=False: supported by traffic_core=fast only"
    )


def test_the_entry_point_refuses_it_with_exit_2(run_pipeline):
    proc = run_pipeline("pipelines.evaluate", "world=no_yield", "test.traffic_core=sumo")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lcbench-evaluate: error: test.traffic_core=")
    assert "env.traffic_sees_ego=False: supported by traffic_core=fast only" in lines[0]


@pytest.fixture
def store(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    return client, tracking.ensure_experiment(client, "transfer", uri)


def test_a_policy_trained_on_the_fast_core_is_tested_in_sumo(store):
    client, exp_id = store
    cfg = small()
    labels = tracking.run_labels(cfg)
    train = train_stage(cfg, client, exp_id, labels, progress=False)
    assert train.status == "finished"
    home = evaluate_stage(cfg, client, exp_id, labels, train.run_id, progress=False)
    sumo = dataclasses.replace(cfg, test=dataclasses.replace(cfg.test, traffic_core="sumo"))
    away = evaluate_stage(sumo, client, exp_id, labels, train.run_id, progress=False)
    assert away.status == "finished" and away.run_id != home.run_id
    # the laps are SUMO's: the same policy on the same test seeds in SUMO's traffic
    env = dataclasses.replace(cfg.env, traffic_core="sumo")
    make_policy = policy_factory(cfg, client, train.run_id)
    assert away.records == run_episodes(env, make_policy, cfg.seed, cfg.test.episodes, False)
    run = client.get_run(away.run_id)
    assert run.data.tags["lcbench.test_core"] == "sumo"
    assert run.data.tags["lcbench.train_run_id"] == train.run_id
    assert run.data.tags["lcbench.config_hash"] == tracking.config_hash(sumo, "test")
    assert run.data.params["test.traffic_core"] == "sumo"
    assert run.data.params["env.traffic_core"] == "fast"  # what it trained in
    assert "lcbench.test_core" not in client.get_run(home.run_id).data.tags
    # found again: the transfer test, and the home test however its core is written
    again = evaluate_stage(sumo, client, exp_id, labels, train.run_id, progress=False)
    assert (again.status, again.run_id) == ("skipped", away.run_id)
    fast = dataclasses.replace(cfg, test=dataclasses.replace(cfg.test, traffic_core="fast"))
    again = evaluate_stage(fast, client, exp_id, labels, train.run_id, progress=False)
    assert (again.status, again.run_id) == ("skipped", home.run_id)
    # the registry takes its test metrics from the test in the training traffic, not SUMO's
    registered = register_policy(client, train.run_id)
    assert registered.version.tags["lcbench.test_run_id"] == home.run_id


def test_a_baseline_is_tested_in_another_core_too(store):
    client, exp_id = store
    cfg = small("keep_lane")
    cfg.test.traffic_core = "sumo"
    labels = tracking.run_labels(cfg)
    result = evaluate_stage(validate(cfg), client, exp_id, labels, progress=False)
    env = dataclasses.replace(cfg.env, traffic_core="sumo")
    assert result.records == run_episodes(env, BASELINES["keep_lane"], 0, 2, False)
    assert client.get_run(result.run_id).data.tags["lcbench.test_core"] == "sumo"
