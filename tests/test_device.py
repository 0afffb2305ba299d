"""The `device` key: cuda refused in one line where torch sees no GPU, an explicit device="cpu"
is the default bit for bit, checkpoints hold CPU copies, and cpu runs keep their hashes."""

from __future__ import annotations

import io
import sys

import pytest
import torch

import pipelines.train
from lcbench import tracking
from lcbench.agents.dqn import DQNLearner, make_checkpoint, train_dqn
from lcbench.agents.network import packed
from lcbench.config import AgentConfig, Config, validate
from lcbench.errors import ConfigError
from lcbench.tracking import identity

no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="torch sees a GPU here")


pytestmark = pytest.mark.usefixtures("one_thread")


def _train_main(monkeypatch, capsys, args: list[str]) -> tuple[int, list[str]]:
    monkeypatch.setattr(sys, "argv", ["lcbench-train", *args])
    with pytest.raises(SystemExit) as exit_:
        pipelines.train.main()
    return exit_.value.code, capsys.readouterr().err.strip().splitlines()


@no_gpu
@pytest.mark.parametrize("method", ["dqn", "keep_lane"])
def test_cuda_without_a_gpu_is_one_line_and_exit_2_before_any_work(
    method, monkeypatch, capsys, tmp_path
):
    db = tmp_path / "store" / "mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{db}")
    args = ["env=smoke", f"method={method}", "device=cuda", "progress=false"]
    code, lines = _train_main(monkeypatch, capsys, args)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("lcbench-train: error: device='cuda': "), lines
    assert "no CUDA device" in lines[0], lines
    assert not db.parent.exists()  # nothing created, let alone simulated


def test_an_unknown_device_is_refused_in_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}")
    code, lines = _train_main(monkeypatch, capsys, ["env=smoke", "device=gpu"])
    assert code == 2 and len(lines) == 1 and "device='gpu'" in lines[0], lines
    assert not (tmp_path / "store").exists()


@no_gpu
def test_validate_refuses_cuda_without_a_gpu():
    cfg = Config()
    cfg.device = "cuda"
    with pytest.raises(ConfigError) as error:
        validate(cfg)
    assert "\n" not in str(error.value) and str(error.value).startswith("device='cuda'")


def _drive(learner: DQNLearner, rounds: int = 30) -> list[dict[int, float]]:
    g = torch.Generator().manual_seed(5)
    k = len(learner)
    from lcbench.agents.replay import Transitions

    losses = []
    for _ in range(rounds):
        obs = (torch.rand(k, 45, 3, generator=g) * 2 - 1, torch.rand(k, 3, generator=g))
        actions = learner.act(*obs, [learner.epsilon(a) for a in range(k)])
        learner.store(
            Transitions(
                grid=obs[0],
                ego=obs[1],
                action=torch.tensor(actions),
                reward=torch.randn(k, generator=g),
                next_grid=torch.rand(k, 45, 3, generator=g) * 2 - 1,
                next_ego=torch.rand(k, 3, generator=g),
                terminated=torch.rand(k, generator=g) < 0.1,
            ),
            list(range(k)),
        )
        losses.append(learner.update(list(range(k))))
    return losses


def _same_state(a: DQNLearner, b: DQNLearner) -> None:
    for agent in range(len(a)):
        sa, sb = a.state_dict(agent), b.state_dict(agent)
        flat_a, flat_b = _tensors(sa), _tensors(sb)
        assert flat_a.keys() == flat_b.keys()
        for key, value in flat_a.items():
            assert torch.equal(value, flat_b[key]), key
        assert {k: v for k, v in sa.items() if not isinstance(v, dict | torch.Tensor)} == {
            k: v for k, v in sb.items() if not isinstance(v, dict | torch.Tensor)
        }


@pytest.mark.parametrize("network", ["paper", "keras_as_run"])
def test_an_explicit_cpu_learner_is_the_default_bit_for_bit(network):
    cfg = AgentConfig(memory_size=64, network=network)
    if network == "keras_as_run":
        cfg.updates_per_decision, cfg.update_batch = 16, 1  # the code's learner
    default = DQNLearner(cfg, seeds=[3, 11])
    explicit = DQNLearner(cfg, seeds=[3, 11], device="cpu")
    assert explicit.device == torch.device("cpu")
    rounds = 30 if network == "paper" else 20
    assert _drive(default, rounds) == _drive(explicit, rounds)  # losses, as floats
    assert torch.equal(default.online.flat, explicit.online.flat)
    assert torch.equal(default.target.flat, explicit.target.flat)
    _same_state(default, explicit)


def _small() -> Config:
    cfg = Config()
    cfg.env.lap_length_m = 120.0
    cfg.agent.memory_size = 200
    cfg.train.episodes, cfg.train.checkpoint_every = 2, 1
    cfg.seed = 4
    return cfg


def _tensors(obj, prefix: str = "") -> dict[str, torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        return {prefix: obj}
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            out.update(_tensors(value, f"{prefix}.{key}"))
        return out
    if isinstance(obj, list | tuple):
        out = {}
        for i, value in enumerate(obj):
            out.update(_tensors(value, f"{prefix}.{i}"))
        return out
    return {}


def test_training_with_device_cpu_is_the_default_and_checkpoints_are_cpu_copies():
    checkpoints: dict[str, list[dict]] = {"default": [], "cpu": []}
    results = {}
    for name in checkpoints:
        cfg = _small()
        if name == "cpu":
            cfg.device = "cpu"
        learner, records, _ = train_dqn(
            [cfg], lambda a, ckpt, new, n=name: checkpoints[n].append(ckpt), progress=False
        )
        results[name] = (learner, records)
    assert results["default"][1] == results["cpu"][1]  # every episode's metrics
    assert torch.equal(results["default"][0].online.flat, results["cpu"][0].online.flat)
    learner = results["cpu"][0]
    storages = {learner.online.flat.untyped_storage().data_ptr()}
    storages |= {learner.target.flat.untyped_storage().data_ptr()}
    storages |= {learner.adam.exp_avg.untyped_storage().data_ptr()}
    storages |= {learner.adam.exp_avg_sq.untyped_storage().data_ptr()}
    for memory in learner.memory.data.values():
        storages |= {column.untyped_storage().data_ptr() for column in memory.values()}
    last = checkpoints["cpu"][-1]
    tensors = _tensors(last)
    assert len(tensors) > 20
    for key, value in tensors.items():
        assert value.device.type == "cpu", key
        assert value.untyped_storage().data_ptr() not in storages, key  # a copy, not a view
    buffer = io.BytesIO()
    torch.save(last, buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=True)
    assert torch.equal(loaded["agent"]["online"], packed(learner.online.flat[0]))
    again = make_checkpoint(learner, 0, last["records"], last["episode"])
    for key, value in _tensors(again).items():
        assert torch.equal(value, tensors[key]), key


def test_a_cpu_run_hashes_as_before_the_key_existed(monkeypatch):
    cfg = _small()
    cpu = tracking.config_hash(cfg), tracking.config_hash(cfg, "test")
    cfg.device = "cuda"  # hashed: a GPU's kernels round differently
    assert tracking.config_hash(cfg) != cpu[0]
    assert tracking.config_hash(cfg, "test") != cpu[1]
    cfg.device = "cpu"
    real = identity.as_dict

    def without_device(c):
        values = real(c)
        del values["device"]
        return values

    monkeypatch.setattr(identity, "as_dict", without_device)  # a Config before `device`
    assert (tracking.config_hash(cfg), tracking.config_hash(cfg, "test")) == cpu
