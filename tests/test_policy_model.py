"""The trained policy as an MLflow Model: logged by the train stage, loaded by pyfunc and by the
test stage alike, refused when it would run another loader, and registered with its test metrics.
Everything against a real SQLite store in a temp dir; the served model is in
test_policy_serving.py."""

from __future__ import annotations

import logging
from pathlib import Path

import mlflow
import numpy as np
import pytest
import torch
import yaml

from lcbench import tracking
from lcbench.agents.network import make_actor
from lcbench.agents.policies import GreedyLaps, greedy_policy, q_network
from lcbench.config import Config
from lcbench.env import LaneChangeEnv
from lcbench.names import POLICY_MODEL, REGISTERED_MODEL, TEST_SUMMARIES
from lcbench.stages import evaluate_stage, load_greedy_policy, train_stage
from lcbench.stages import train as train_module
from lcbench.stages.policy import q_network_state_of
from lcbench.stages.policy_model import SIGNATURE, find_policy_model, log_policy_model
from lcbench.stages.register import register_policy


def observations(n: int = 40, every: int = 1, lap_m: float = 300.0) -> dict[str, np.ndarray]:
    """Real observations of laps under random actions (every `every`-th), as one batch."""
    env = LaneChangeEnv(config={"lap_length_m": lap_m})
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    out, steps = [obs], 0
    while len(out) < n:
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
        steps += 1
        if steps % every == 0:
            out.append(obs)
        if terminated or truncated:
            obs, _ = env.reset(seed=len(out))
    env.close()
    return {key: np.stack([o[key] for o in out]) for key in ("grid", "ego")}


def spread(n: int = 200, scale: float = 30.0, seed: int = 0) -> dict[str, np.ndarray]:
    """Inputs far outside the env's range (every cell and ego value uniform in [-30, 30]),
    seeded: where a barely trained (or freshly initialised) network's greedy actions differ.
    On the env's own observations they are one action, which a loader that answers a constant
    would match."""
    rng = np.random.default_rng(seed)
    return {
        "grid": rng.uniform(-scale, scale, (n, 45, 3)).astype(np.float32),
        "ego": rng.uniform(-scale, scale, (n, 3)).astype(np.float32),
    }


def mixed(n: int = 40, **kwargs) -> dict[str, np.ndarray]:
    """`observations(n)`, then `spread()`: one batch."""
    real, far = observations(n, **kwargs), spread()
    return {key: np.concatenate([real[key], far[key]]) for key in ("grid", "ego")}


def one_by_one(policy, batch: dict[str, np.ndarray]) -> list[int]:
    return [policy({"grid": g, "ego": e}) for g, e in zip(batch["grid"], batch["ego"], strict=True)]


def small() -> Config:
    cfg = Config()
    cfg.method.name = "dqn"
    cfg.env.lap_length_m = 150.0
    cfg.agent.memory_size = 500
    cfg.train.episodes, cfg.train.checkpoint_every = 2, 1
    cfg.test.episodes = 1
    cfg.progress = False
    return cfg


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A store with a real trained and tested run: (uri, client, experiment id, train, test)."""
    root = tmp_path_factory.mktemp("policy")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = tracking.connect(uri)
    exp_id = tracking.ensure_experiment(client, "policy", uri)
    cfg = small()
    labels = tracking.run_labels(cfg)
    train = train_stage(cfg, client, exp_id, labels, progress=False)
    test = evaluate_stage(cfg, client, exp_id, labels, train_run_id=train.run_id, progress=False)
    assert train.status == test.status == "finished"
    return uri, client, exp_id, train.run_id, test.run_id


@pytest.fixture
def fluent_uri(monkeypatch):
    """Point MLflow's fluent API (`mlflow.pyfunc.load_model("runs:/...")`) at a store."""

    def use(uri: str) -> None:
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        assert mlflow.get_tracking_uri() == uri

    return use


def test_a_finished_train_run_holds_its_greedy_policy_as_an_mlflow_model(trained, fluent_uri):
    uri, client, _, run_id, _ = trained
    model = find_policy_model(client, run_id)
    assert model is not None and model.name == POLICY_MODEL and model.source_run_id == run_id
    outputs = client.get_run(run_id).outputs.model_outputs
    assert [(o.model_id, o.step) for o in outputs] == [(model.model_id, 1)]  # last episode
    assert model.tags["lcbench.method"] == "dqn" and model.params["agent.lr"] == "0.00025"
    # the raw state dict stays beside it, and the model acts exactly as it does
    state = tracking.load_q_network(client, run_id)
    assert {a.path for a in client.list_artifacts(run_id, "model")} == {"model/q_network.pt"}
    fluent_uri(uri)
    pyfunc = mlflow.pyfunc.load_model(f"runs:/{run_id}/{POLICY_MODEL}")
    assert pyfunc.metadata.signature == SIGNATURE
    assert pyfunc.metadata.metadata["network"] == "paper"
    batch = mixed()
    actions = pyfunc.predict(batch)
    assert actions.dtype == np.int64 and actions.shape == (len(batch["grid"]),)
    expected = one_by_one(greedy_policy(state), batch)
    assert actions.tolist() == expected and set(expected) == {0, 1, 2}
    assert actions.tolist() == one_by_one(load_greedy_policy(run_id, uri), batch)  # test stage's
    example = pyfunc.input_example
    assert example["grid"].shape == (2, 45, 3) and example["ego"].dtype == np.float32
    assert pyfunc.predict(example).shape == (2,)


def test_both_networks_are_served_alike(trained, fluent_uri):
    uri, client, exp_id, _, _ = trained
    run = tracking.start_run(client, exp_id, "keras", {})
    torch.manual_seed(1)
    state = make_actor(network="keras_as_run").state_dict()
    log_policy_model(client, run.run_id, state)
    run.finish()
    fluent_uri(uri)
    pyfunc = mlflow.pyfunc.load_model(f"runs:/{run.run_id}/{POLICY_MODEL}")
    assert pyfunc.metadata.metadata["network"] == "keras_as_run"
    batch = observations(12)
    actions = pyfunc.predict(batch).tolist()
    assert actions == one_by_one(greedy_policy(state), batch) and len(set(actions)) > 1


@pytest.mark.parametrize("kind", ["paper", "keras_as_run"])
def test_the_test_stages_joint_forward_is_each_served_models_bit_for_bit(trained, kind):
    """GreedyLaps (K laps, one forward of K networks) against each MLflow Model alone: the same
    Q-values bit for bit and the served actions, whichever laps share the pass or sit out."""
    uri, client, exp_id, _, _ = trained
    states, served, run_ids = [], [], []
    for seed in range(3):
        run = tracking.start_run(client, exp_id, f"{kind}-{seed}", {})
        torch.manual_seed(seed)
        states.append(make_actor(network=kind).state_dict())
        log_policy_model(client, run.run_id, states[-1])
        run.finish()
        served.append(load_greedy_policy(run.run_id, uri))
        run_ids.append(run.run_id)
    joint = GreedyLaps([q_network_state_of(client, r) for r in run_ids])  # as the stage loads
    batch = mixed(12) if kind == "paper" else observations(12)
    grids, egos = batch["grid"], batch["ego"]
    n = len(grids)
    for i in range(n):
        lap_obs = [{"grid": grids[(i + k) % n], "ego": egos[(i + k) % n]} for k in range(3)]
        lap_obs[i % 3] = None if i % 4 == 0 else lap_obs[i % 3]  # a lap that is done
        actions = joint(lap_obs)
        for k, obs in enumerate(lap_obs):
            assert actions[k] == (None if obs is None else served[k](obs))
        grid = torch.from_numpy(np.stack([grids[(i + k) % n] for k in range(3)]))[:, None]
        ego = torch.from_numpy(np.stack([egos[(i + k) % n] for k in range(3)]))[:, None]
        with torch.no_grad():
            q = joint.net(grid, ego)
            for k in range(3):
                alone = q_network(states[k])(grid[k], ego[k])
                assert torch.equal(q[k], alone)
    answered = [
        served[k]({"grid": g, "ego": e}) for k in range(3) for g, e in zip(grids, egos, strict=True)
    ]
    assert len(set(answered)) > 1


def test_a_run_with_only_the_state_dict_falls_back_to_it_in_one_line(trained, caplog):
    uri, client, exp_id, _, _ = trained
    run = tracking.start_run(client, exp_id, "old", {})
    torch.manual_seed(5)  # weights whose greedy actions on `spread()` are all three
    state = make_actor().state_dict()
    run.save_q_network(state)
    run.finish()
    with caplog.at_level(logging.INFO, logger="lcbench"):
        policy = load_greedy_policy(run.run_id, uri)
    batch = mixed(8)
    expected = one_by_one(greedy_policy(state), batch)
    assert one_by_one(policy, batch) == expected and set(expected) == {0, 1, 2}
    lines = [r.getMessage() for r in caplog.records if "has no MLflow Model" in r.getMessage()]
    assert len(lines) == 1 and run.run_id in lines[0] and "model/q_network.pt" in lines[0]


def test_a_model_naming_another_loader_is_refused(trained):
    uri, client, exp_id, _, _ = trained
    run = tracking.start_run(client, exp_id, "tampered", {})
    model = log_policy_model(client, run.run_id, make_actor().state_dict())
    run.finish()
    mlmodel = Path(model.artifact_location.removeprefix("file://")) / "MLmodel"
    meta = yaml.safe_load(mlmodel.read_text())
    meta["flavors"]["python_function"]["loader_module"] = "mlflow.pyfunc.model"  # cloudpickle
    mlmodel.write_text(yaml.safe_dump(meta))
    with pytest.raises(tracking.TrackingError, match="refusing to run code from an artifact"):
        load_greedy_policy(run.run_id, uri)


class _Payload:
    """Unpickled without weights_only, this creates the marker file: code from data."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_model_weights_that_would_run_code_are_refused(trained, tmp_path):
    uri, client, exp_id, _, _ = trained
    run = tracking.start_run(client, exp_id, "evil", {})
    model = log_policy_model(client, run.run_id, make_actor().state_dict())
    run.finish()
    marker = tmp_path / "pwned"
    weights = Path(model.artifact_location.removeprefix("file://")) / "data" / "q_network.pt"
    torch.save({"head.0.weight": _Payload(marker)}, weights)
    with pytest.raises(tracking.TrackingError, match="does not load as weights only"):
        load_greedy_policy(run.run_id, uri)
    assert not marker.exists()


def test_a_policy_model_left_unfinished_is_replaced(trained, fluent_uri):
    """A kill while the model was logged leaves it PENDING; the resumed run logs it again, and
    `runs:/<id>/policy` names the new one alone."""
    uri, client, exp_id, _, _ = trained
    run = tracking.start_run(client, exp_id, "killed", {})
    pending = client.create_logged_model(exp_id, name=POLICY_MODEL, source_run_id=run.run_id)
    state = make_actor().state_dict()
    model = log_policy_model(client, run.run_id, state)
    run.finish()
    found = client.search_logged_models([exp_id], filter_string=f"source_run_id = '{run.run_id}'")
    assert [m.model_id for m in found] == [model.model_id] != [pending.model_id]
    fluent_uri(uri)
    pyfunc = mlflow.pyfunc.load_model(f"runs:/{run.run_id}/{POLICY_MODEL}")
    assert pyfunc.metadata.model_id == model.model_id


def test_a_run_stopped_while_logging_its_policy_resumes_and_logs_it(tmp_path, monkeypatch):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    exp_id = tracking.ensure_experiment(client, "stopped", uri)
    cfg = small()
    labels = tracking.run_labels(cfg)

    def store_gone(*args, **kwargs):
        raise OSError("No space left on device")

    monkeypatch.setattr(train_module, "log_policy_model", store_gone)
    with pytest.raises(tracking.TrackingError, match="could not log its policy.*rerun the same"):
        train_stage(cfg, client, exp_id, labels, progress=False)
    (run,) = client.search_runs([exp_id])
    assert run.info.status == "RUNNING" and find_policy_model(client, run.info.run_id) is None
    monkeypatch.undo()
    resumed = train_stage(cfg, client, exp_id, labels, progress=False)
    assert (resumed.status, resumed.run_id) == ("finished", run.info.run_id)
    history = client.get_metric_history(run.info.run_id, "train/decisions")
    assert sorted(m.step for m in history) == [0, 1]  # no episode trained or logged twice
    state = tracking.load_q_network(client, run.info.run_id)
    batch = mixed(8)
    policy = load_greedy_policy(run.info.run_id, uri)
    expected = one_by_one(greedy_policy(state), batch)
    assert one_by_one(policy, batch) == expected and set(expected) == {0, 1, 2}
    assert find_policy_model(client, run.info.run_id) is not None


def test_a_registered_version_carries_the_test_metrics(trained, fluent_uri):
    uri, client, _, run_id, test_id = trained
    done = register_policy(client, run_id)
    version = done.version
    assert done.new and not done.logged_model
    assert (version.name, str(version.version), version.run_id) == (REGISTERED_MODEL, "1", run_id)
    model = find_policy_model(client, run_id)
    assert done.model_id == model.model_id and version.source == model.artifact_location
    metrics = client.get_run(test_id).data.metrics
    assert {k: float(version.tags[k]) for k in TEST_SUMMARIES} == pytest.approx(
        {k: metrics[k] for k in TEST_SUMMARIES}, rel=1e-5
    )
    assert version.tags["lcbench.method"] == "dqn" and version.tags["lcbench.seed"] == "0"
    assert version.tags["lcbench.train_run_id"] == run_id
    assert version.tags["lcbench.test_run_id"] == test_id
    speed = metrics["test/mean_avg_speed_mph"]
    assert f"{speed:.1f} MPH" in version.description and test_id in version.description
    again = register_policy(client, run_id)
    assert not again.new and str(again.version.version) == "1"
    fluent_uri(uri)
    batch = mixed(8)
    latest = mlflow.pyfunc.load_model(f"models:/{REGISTERED_MODEL}/latest")
    expected = one_by_one(greedy_policy(tracking.load_q_network(client, run_id)), batch)
    assert latest.predict(batch).tolist() == expected and set(expected) == {0, 1, 2}
    assert expected == one_by_one(load_greedy_policy(run_id, uri), batch)


def _finished_train_run(client, exp_id, tested: bool) -> str:
    """A train run as an older lcbench left it: the state dict, no MLflow Model."""
    tags = {"lcbench.stage": "train", "lcbench.method": "rule_dqn", "lcbench.seed": "7"}
    run = tracking.start_run(client, exp_id, "older", tags)
    run.log_config({"train": {"episodes": 4}})
    run.save_q_network(make_actor().state_dict())
    run.finish()
    if tested:
        test_tags = {"lcbench.stage": "test", "lcbench.train_run_id": run.run_id}
        test = tracking.start_run(client, exp_id, "older-test", test_tags)
        test.log_summary({k: 0.5 for k in TEST_SUMMARIES})
        test.finish()
    return run.run_id


def test_registering_an_older_run_logs_its_model_first(trained):
    _, client, exp_id, _, _ = trained
    run_id = _finished_train_run(client, exp_id, tested=True)
    assert find_policy_model(client, run_id) is None
    done = register_policy(client, run_id, "older-policy")
    assert done.new and done.logged_model and str(done.version.version) == "1"
    assert done.model_id == find_policy_model(client, run_id).model_id
    assert [o.step for o in client.get_run(run_id).outputs.model_outputs] == [3]


def test_what_cannot_be_registered_is_one_line_and_registers_nothing(trained):
    _, client, exp_id, _, test_id = trained
    untested = _finished_train_run(client, exp_id, tested=False)
    running = tracking.start_run(client, exp_id, "running", {"lcbench.stage": "train"}).run_id
    cases = [
        ("0" * 32, "no such run"),
        (test_id, "not a FINISHED train run (stage test"),
        (running, "not a FINISHED train run (stage train, status RUNNING"),
        (untested, "has no FINISHED test run"),
    ]
    for run_id, message in cases:
        with pytest.raises(tracking.TrackingError, match=message.replace("(", r"\(")) as err:
            register_policy(client, run_id, "refused")
        assert "\n" not in str(err.value)
    assert client.search_registered_models("name = 'refused'") == []
    assert find_policy_model(client, untested) is None
