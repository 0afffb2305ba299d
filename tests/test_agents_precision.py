"""`agent.precision=bfloat16`: the network's matrix products in bfloat16 (torch's autocast), an
optional speed mode. A seed's results still do not depend on K or its slot, the mode is really
used (other bits than float32, close to them), it is refused by name in one line, and float32
runs keep the hashes they had before the key existed."""

from __future__ import annotations

import pytest
import torch

from lcbench import tracking
from lcbench.agents import network
from lcbench.agents.dqn import train_dqn
from lcbench.agents.network import LaneChangeQNet, StackedQNet
from lcbench.config import Config, validate
from lcbench.errors import ConfigError
from lcbench.tracking import identity

pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(seed: int, precision: str = "bfloat16") -> Config:
    cfg = Config()
    cfg.env.lap_length_m, cfg.env.traffic_core = 150.0, "fast"
    cfg.agent.memory_size, cfg.agent.epsilon.decay = 500, 0.99
    cfg.agent.precision = precision
    cfg.train.episodes, cfg.train.checkpoint_every = 3, 1
    cfg.seed = seed
    return cfg


def _train(cfgs):
    return train_dqn(cfgs, lambda *_: None, progress=False)


def test_a_bf16_seed_trained_beside_others_gives_what_it_gives_alone():
    alone, (records,), _ = _train([_cfg(5)])
    shared, together, _ = _train([_cfg(s) for s in (4, 5, 6)])
    assert together[1] == records
    assert torch.equal(shared.online.flat[1], alone.online.flat[0])
    assert torch.equal(shared.adam.exp_avg_sq[1], alone.adam.exp_avg_sq[0])
    reference, _, _ = _train([_cfg(5, "float32")])
    assert not torch.equal(reference.online.flat[0], alone.online.flat[0])  # the mode is used
    assert alone.online.flat.dtype == torch.float32  # parameters and Adam stay float32


def test_bf16_q_values_are_close_to_float32_and_not_equal():
    nets = [LaneChangeQNet() for _ in range(3)]
    g = torch.Generator().manual_seed(0)
    grid, ego = torch.rand(3, 16, 45, 3, generator=g) * 2 - 1, torch.rand(3, 16, 3, generator=g)
    exact = StackedQNet.from_nets(nets)(grid, ego)
    fast = StackedQNet.from_nets(nets, precision="bfloat16")(grid, ego)
    assert fast.dtype == torch.float32 and fast.shape == exact.shape
    assert not torch.equal(fast, exact)
    scale = exact.abs().max()
    assert (fast - exact).abs().max() < 0.05 * scale


def test_an_unknown_precision_is_refused_in_one_line():
    cfg = Config()
    cfg.agent.precision = "float16"
    with pytest.raises(ConfigError) as error:
        validate(cfg)
    assert "\n" not in str(error.value) and "agent.precision" in str(error.value)


def test_float32_runs_hash_as_before_the_key_existed(monkeypatch):
    cfg = _cfg(4, "float32")
    before = tracking.config_hash(cfg), tracking.config_hash(cfg, "test")
    cfg.agent.precision = "bfloat16"
    assert tracking.config_hash(cfg) != before[0]
    assert tracking.config_hash(cfg, "test") != before[1]
    cfg.agent.precision = "float32"
    real = identity.as_dict

    def without_precision(c):
        values = real(c)
        del values["agent"]["precision"]
        return values

    monkeypatch.setattr(identity, "as_dict", without_precision)  # a Config before the key
    assert (tracking.config_hash(cfg), tracking.config_hash(cfg, "test")) == before


def test_bfloat16_without_native_units_warns_in_one_line(monkeypatch):
    assert isinstance(network.native_bfloat16(), bool)  # torch still reports it
    monkeypatch.setattr(network, "native_bfloat16", lambda device="cpu": False)
    line = network.precision_warning("bfloat16", "cpu")
    assert "\n" not in line and "agent.precision=bfloat16" in line and "slower" in line
    assert network.precision_warning("float32", "cpu") is None
    monkeypatch.setattr(network, "native_bfloat16", lambda device="cpu": True)
    assert network.precision_warning("bfloat16", "cpu") is None
