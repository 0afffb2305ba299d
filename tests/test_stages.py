"""The stages' contract with the store: what is found again, skipped, resumed or refused."""

from __future__ import annotations

import logging
import time

import pytest
import torch

from lcbench import semantics, tracking
from lcbench.agents import network
from lcbench.agents.evaluate import run_episodes
from lcbench.agents.policies import BASELINES
from lcbench.config import Config, env_under_test
from lcbench.errors import ConfigError
from lcbench.names import GIT_COMMIT_TAG
from lcbench.report.data import _test_cost
from lcbench.stages import evaluate_stage, evaluate_stages, train_stage
from lcbench.stages.policy import policy_factory
from lcbench.stages.policy_model import find_policy_model, log_policy_model
from lcbench.stages.train import equal_reward_source, train_stages
from lcbench.tracking import run as run_module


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


def steering_state(seed: int) -> dict:
    """A paper network that steers by its ego vector, so its greedy actions change along a lap
    (a fresh network answers one action on the env's observations): keep at 0.5 + seed / 10,
    right while a lane to the right exists (ego[2]), left when slow (3 (0.85 - speed))."""
    net = network.LaneChangeQNet()
    ego = network.CONV_OUT  # the ego vector's first column in head.0
    with torch.no_grad():
        for param in net.parameters():
            param.zero_()
        head = dict(net.head.named_parameters())
        head["0.weight"][0, ego + 2], head["0.weight"][1, ego], head["0.bias"][1] = 1, -3, 2.55
        head["2.weight"][0, 0], head["2.weight"][1, 1] = 1, 1
        head["4.weight"][1, 0], head["4.weight"][2, 1], head["4.bias"][0] = 1, 1, 0.5 + seed / 10
    return network.make_actor(net).state_dict()


def trained_runs(client, exp_id, cfgs) -> list[str]:
    """Finished train runs of `cfgs`, each with a steering policy as its MLflow Model."""
    ids = []
    for cfg in cfgs:
        tags = tracking.run_tags(cfg, tracking.run_labels(cfg), "train")
        run = tracking.start_run(client, exp_id, f"train-{cfg.seed}", tags)
        log_policy_model(client, run.run_id, steering_state(cfg.seed))
        run.finish()
        ids.append(run.run_id)
    return ids


def seeds_of(method: str, seeds=(0, 1, 2), episodes: int = 3) -> list[Config]:
    out = []
    for seed in seeds:
        cfg = small(method)
        cfg.env.lap_length_m, cfg.seed, cfg.test.episodes = 400.0, seed, episodes
        out.append(cfg)
    return out


def test_the_seeds_of_a_job_test_together_each_as_it_tests_alone(store):
    """One traffic core and one forward pass for the K seeds' test laps; each seed's records are
    its served model's laps alone, its run its own; found again, all are skipped."""
    client, exp_id = store
    cfgs = seeds_of("dqn")
    ids = trained_runs(client, exp_id, cfgs)
    labels = [tracking.run_labels(c) for c in cfgs]
    spent = time.process_time()
    tests = evaluate_stages(cfgs, client, exp_id, labels, ids, progress=False)
    spent = time.process_time() - spent
    alone = [
        run_episodes(env_under_test(c), policy_factory(c, client, i), c.seed, 3, False)
        for c, i in zip(cfgs, ids, strict=True)
    ]
    assert [t.status for t in tests] == ["finished"] * 3
    assert [t.records for t in tests] == alone
    lengths = {r["decisions"] for records in alone for r in records}
    changes = [r["lane_changes"] for records in alone for r in records]
    assert len(lengths) > 3 and 0 < min(changes) < max(changes)  # laps end apart; policies act
    for cfg, test, train_id in zip(cfgs, tests, ids, strict=True):
        run = client.get_run(test.run_id)
        assert run.info.status == "FINISHED" and run.data.tags["lcbench.train_run_id"] == train_id
        assert run.data.tags["lcbench.config_hash"] == tracking.config_hash(cfg, "test")
        assert run.data.metrics["test/mean_lane_changes"] == test.summary["test/mean_lane_changes"]
    # each run's cost is its share of the laps and its own logging: together, the stage's
    costs = [_test_cost(client.get_run(t.run_id)) for t in tests]
    assert all(c["run_s"] > 0 and c["perf/cpu_seconds"] > 0 for c in costs)
    assert sum(c["perf/cpu_seconds"] for c in costs) <= spent
    again = evaluate_stages(cfgs, client, exp_id, labels, ids, progress=False)
    assert [(t.status, t.run_id) for t in again] == [("skipped", t.run_id) for t in tests]


def test_a_seed_already_tested_is_skipped_and_the_others_test_together(store):
    client, exp_id = store
    cfgs = seeds_of("dqn", episodes=2)
    ids = trained_runs(client, exp_id, cfgs)
    labels = [tracking.run_labels(c) for c in cfgs]
    first = evaluate_stage(cfgs[1], client, exp_id, labels[1], ids[1], progress=False)
    tests = evaluate_stages(cfgs, client, exp_id, labels, ids, progress=False)
    assert [t.status for t in tests] == ["finished", "skipped", "finished"]
    assert tests[1].run_id == first.run_id
    for k in (0, 2):
        make = policy_factory(cfgs[k], client, ids[k])
        assert tests[k].records == run_episodes(cfgs[k].env, make, cfgs[k].seed, 2, False)


def test_a_baselines_seeds_test_together_each_as_alone(store):
    client, exp_id = store
    cfgs = seeds_of("mobil", seeds=(0, 1), episodes=2)
    labels = [tracking.run_labels(c) for c in cfgs]
    tests = evaluate_stages(cfgs, client, exp_id, labels, [None, None], progress=False)
    for cfg, test in zip(cfgs, tests, strict=True):
        assert test.records == run_episodes(cfg.env, BASELINES["mobil"], cfg.seed, 2, False)
    assert tests[0].records != tests[1].records


def test_a_job_of_two_methods_and_rewards_trains_and_tests_each_run_as_alone(store, tmp_path):
    """DQN (paper reward) and rule-based DQN (speed_only) of one seed in one job: each train
    run is its own config's (hash, method, reward) with the metric history it has trained in a
    job of its own; their test laps, driven together, each give that run's laps alone."""
    client, exp_id = store
    dqn, rule_dqn = seeds_of("dqn", seeds=(0,), episodes=2)[0], small("rule_dqn")
    rule_dqn.env.rules.enabled, rule_dqn.env.reward = True, "speed_only"
    rule_dqn.env.lap_length_m, rule_dqn.test.episodes = dqn.env.lap_length_m, 2
    cfgs = [dqn, rule_dqn]
    labels = [tracking.run_labels(c) for c in cfgs]
    trains = train_stages(cfgs, client, exp_id, labels, progress=False)
    assert [t.status for t in trains] == ["finished", "finished"]
    other = tracking.connect(f"sqlite:///{tmp_path / 'alone.db'}")
    other_exp = tracking.ensure_experiment(other, "alone", f"sqlite:///{tmp_path / 'alone.db'}")
    for cfg, label, train in zip(cfgs, labels, trains, strict=True):
        run = client.get_run(train.run_id)
        assert run.data.tags["lcbench.config_hash"] == tracking.config_hash(cfg)
        assert run.data.params["method.name"] == cfg.method.name
        assert run.data.params["env.reward"] == cfg.env.reward
        (alone,) = train_stages([cfg], other, other_exp, [label], progress=False)
        assert _histories(client, train.run_id) == _histories(other, alone.run_id)
    assert _histories(client, trains[0].run_id) != _histories(client, trains[1].run_id)
    ids = [t.run_id for t in trains]
    tests = evaluate_stages(cfgs, client, exp_id, labels, ids, progress=False)
    for cfg, test, train_id in zip(cfgs, tests, ids, strict=True):
        make = policy_factory(cfg, client, train_id)
        assert test.records == run_episodes(env_under_test(cfg), make, cfg.seed, 2, False)
        assert client.get_run(test.run_id).data.params["env.reward"] == cfg.env.reward


def test_a_job_refuses_agents_of_other_traffic_before_opening_a_run(store):
    client, exp_id = store
    cfgs = seeds_of("dqn", seeds=(0, 1))
    cfgs[1].env.traffic_density = 20.0
    labels = [tracking.run_labels(c) for c in cfgs]
    with pytest.raises(ConfigError, match="share env.traffic_density"):
        train_stages(cfgs, client, exp_id, labels, progress=False)
    with pytest.raises(ConfigError, match="share env.traffic_density"):
        evaluate_stages(cfgs, client, exp_id, labels, [None, None], progress=False)
    assert client.search_runs([exp_id]) == []


def test_new_runs_started_together_wait_once_for_rivals(store, monkeypatch):
    client, exp_id = store
    waits = []
    monkeypatch.setattr(run_module.time, "sleep", waits.append)
    cfgs = seeds_of("dqn")
    specs = [
        (f"s{c.seed}", tracking.run_tags(c, tracking.run_labels(c), "train"), {"x": str(c.seed)})
        for c in cfgs
    ]
    runs = tracking.start_owned_runs(client, exp_id, specs)
    assert len(waits) == 1 and all(isinstance(r, tracking.Run) for r in runs)
    assert len({r.run_id for r in runs}) == 3
    for run in runs:
        run.finish()


def _learned(seeds=(0, 1, 2), reward: str = "paper") -> list[Config]:
    """Short training runs; in them seed 0 collides and seeds 1 and 2 never do (asserted)."""
    out = []
    for seed in seeds:
        cfg = small()
        cfg.seed, cfg.env.reward, cfg.env.lap_length_m, cfg.train.episodes = seed, reward, 300.0, 3
        out.append(cfg)
    return out


def _train(client, exp_id, cfgs, **tracking_keys):
    for cfg in cfgs:
        for key, value in tracking_keys.items():
            setattr(cfg.tracking, key, value)
    labels = [tracking.run_labels(c) for c in cfgs]
    return train_stages(cfgs, client, exp_id, labels, progress=False)


def _histories(client, run_id: str) -> dict:
    names = [k for k in client.get_run(run_id).data.metrics if k.startswith("train/")]
    return {
        k: sorted((m.step, m.value) for m in client.get_metric_history(run_id, k)) for k in names
    }


def _same_tensors(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same_tensors(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_a_reward_variant_whose_terms_never_fired_is_copied_and_equals_its_training(
    store, monkeypatch
):
    """heavy_collision differs from paper only in r_co: the paper runs that never collided are
    copied (their rewards were the same at every decision), the one that did trains; each
    copy equals, bit for bit, the run trained without copying (another experiment)."""
    client, exp_id = store
    paper = _train(client, exp_id, _learned())
    collisions = [sum(r["collisions"] for r in p.records) for p in paper]
    assert collisions[0] > 0 and collisions[1:] == [0, 0]  # the test's premise
    loads, load = [], tracking.Run.load_checkpoint
    with monkeypatch.context() as patched:
        patched.setattr(tracking.Run, "load_checkpoint", lambda r: loads.append(r) or load(r))
        assert equal_reward_source(_learned(reward="heavy_collision")[0], client, exp_id) is None
    assert loads == []  # its logged collisions said no: no checkpoint fetched
    heavy = _train(client, exp_id, _learned(reward="heavy_collision"))
    assert [r.status for r in heavy] == ["finished", "copied", "copied"]
    fresh_id = tracking.ensure_experiment(client, "trained", client.tracking_uri)
    fresh = _train(client, fresh_id, _learned(reward="heavy_collision"), reuse_equal_rewards=False)
    assert [r.status for r in fresh] == ["finished"] * 3
    for k, (h, f) in enumerate(zip(heavy, fresh, strict=True)):
        run = client.get_run(h.run_id)
        assert run.info.status == "FINISHED" and run.data.params["env.reward"] == "heavy_collision"
        assert run.data.tags.get("lcbench.copied_from") == (paper[k].run_id if k else None)
        heavy_hash = tracking.config_hash(_learned(reward="heavy_collision")[k])
        assert run.data.tags["lcbench.config_hash"] == heavy_hash
        assert _histories(client, h.run_id) == _histories(client, f.run_id)
        mine, theirs = (tracking.Run(client, i).load_checkpoint() for i in (h.run_id, f.run_id))
        assert "segment" not in mine or k == 0  # a copy has no training cost of its own
        assert _same_tensors(mine["agent"], theirs["agent"])
        assert _same_tensors(mine["q_network"], theirs["q_network"])
        assert _same_tensors(
            tracking.load_q_network(client, h.run_id), tracking.load_q_network(client, f.run_id)
        )
        assert find_policy_model(client, h.run_id).source_run_id == h.run_id  # its own Model
    chain = _train(client, exp_id, _learned(reward="chain_collision"))
    assert [r.status for r in chain] == ["copied"] * 3  # no chain collision in any
    again = _train(client, exp_id, _learned(reward="heavy_collision"))
    assert [(r.status, r.run_id) for r in again] == [("skipped", r.run_id) for r in heavy]


def test_a_copy_stopped_midway_resumes_into_the_same_run(store, monkeypatch):
    client, exp_id = store
    paper = _train(client, exp_id, _learned(seeds=(1,)))
    real_log = tracking.Run.log_episodes

    def interrupted(self, records, prefix, keys):
        real_log(self, records[:1], prefix, keys)
        raise KeyboardInterrupt

    monkeypatch.setattr(tracking.Run, "log_episodes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _train(client, exp_id, _learned(seeds=(1,), reward="chain_collision"))
    monkeypatch.setattr(tracking.Run, "log_episodes", real_log)
    (stopped,) = client.search_runs([exp_id], "tags.`lcbench.copied_from` != ''")
    assert stopped.info.status == "KILLED"
    (resumed,) = _train(client, exp_id, _learned(seeds=(1,), reward="chain_collision"))
    assert resumed.status == "finished" and resumed.run_id == stopped.info.run_id
    assert resumed.records == paper[0].records
    assert _histories(client, resumed.run_id) == _histories(client, paper[0].run_id)
    assert client.get_run(resumed.run_id).info.status == "FINISHED"


def test_no_copy_without_skip_finished(store):
    client, exp_id = store
    _train(client, exp_id, _learned(seeds=(1,)))
    (again,) = _train(
        client, exp_id, _learned(seeds=(1,), reward="chain_collision"), skip_finished=False
    )
    assert again.status == "finished"


def test_a_run_of_a_worlds_reward_override_is_found_for_a_named_variant(store):
    """original_code = paper with r_co = -20 (world code_collision_penalty's override) plus a
    charge for vetoed requests, which a DQN without the rule filter never has: the same run."""
    client, exp_id = store
    overridden = _learned(seeds=(0,))
    overridden[0].env.reward_overrides = {"r_co": -20.0}
    (source,) = _train(client, exp_id, overridden)
    assert sum(r["collisions"] for r in source.records) > 0  # r_co fired, and is the same
    (copied,) = _train(client, exp_id, _learned(seeds=(0,), reward="original_code"))
    assert copied.status == "copied" and source.run_id in copied.reason
    fresh_id = tracking.ensure_experiment(client, "trained", client.tracking_uri)
    (fresh,) = _train(
        client, fresh_id, _learned(seeds=(0,), reward="original_code"), reuse_equal_rewards=False
    )
    assert _histories(client, copied.run_id) == _histories(client, fresh.run_id)
    assert _same_tensors(
        tracking.load_q_network(client, copied.run_id),
        tracking.load_q_network(client, fresh.run_id),
    )
