"""`agent.kernels=fused`: the paper network's conv2 as shifted row products and torch's fused
Adam. Other rounding than the reference kernels, the same functions; and the contracts every
learner keeps: a seed's results do not depend on K, and a resume continues exactly."""

from __future__ import annotations

import io

import pytest
import torch

from lcbench.agents.dqn import DQNLearner, train_dqn
from lcbench.agents.network import LaneChangeQNet, StackedQNet
from lcbench.agents.optim import StackedAdam
from lcbench.agents.replay import Transitions
from lcbench.config import AgentConfig, Config, validate
from lcbench.errors import ConfigError
from lcbench.tracking.identity import config_hash

pytestmark = pytest.mark.usefixtures("one_thread")


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def _nets(k: int) -> list[LaneChangeQNet]:
    out = []
    for seed in range(k):
        torch.manual_seed(seed)
        out.append(LaneChangeQNet())
    return out


def _inputs(k: int, b: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    grid = (torch.rand(k, b, 45, 3, generator=g) < 0.2).float()
    grid[..., 28:32, 1] = 0.5  # the ego's rows, as the encoding marks them
    return grid, torch.rand(k, b, 3, generator=g)


@pytest.mark.parametrize("batch", [1, 16])
def test_fused_conv2_gives_the_reference_q_values_and_gradients_up_to_rounding(batch):
    nets = _nets(3)
    reference = StackedQNet.from_nets(nets)
    fused = StackedQNet.from_nets(nets, kernels="fused")
    grid, ego = _inputs(3, batch)
    q_ref, q_fused = reference(grid, ego), fused(grid, ego)
    assert q_fused.shape == q_ref.shape == (3, batch, 3)
    assert _relative(q_fused, q_ref) < 1e-5
    grads_ref = torch.autograd.grad(q_ref.square().sum(), list(reference.params.values()))
    grads_fused = torch.autograd.grad(q_fused.square().sum(), list(fused.params.values()))
    for name, a, b in zip(reference.params, grads_fused, grads_ref, strict=True):
        assert a.shape == b.shape, name
        assert _relative(a, b) < 1e-4, name
    # the conv2 weight gradient is the one whose layout the fused backward rebuilds
    assert _relative(grads_fused[2], grads_ref[2]) < 1e-5


def test_fused_conv2_of_an_agent_does_not_depend_on_the_others():
    nets = _nets(3)
    grid, ego = _inputs(3, 16)
    together = StackedQNet.from_nets(nets, kernels="fused")(grid, ego)
    alone = StackedQNet.from_nets(nets[1:2], kernels="fused")(grid[1:2], ego[1:2])
    assert torch.equal(together[1], alone[0])


def test_fused_adam_is_adam_and_leaves_masked_agents_alone():
    torch.manual_seed(0)
    start = torch.randn(3, 96)
    grads = [torch.randn(3, 96) for _ in range(40)]
    ref_params, fused_params = start.clone(), start.clone()
    ref, fused = StackedAdam(ref_params, 1e-3), StackedAdam(fused_params, 1e-3, fused=True)
    for t, g in enumerate(grads):
        mask = torch.tensor([True, t % 3 == 0, t < 20])
        before = fused_params.clone(), fused.exp_avg.clone(), fused.exp_avg_sq.clone()
        ref.step(g, mask)
        fused.step(g, mask)
        after = fused_params, fused.exp_avg, fused.exp_avg_sq
        for agent in (~mask).nonzero().flatten().tolist():
            for now, then in zip(after, before, strict=True):
                assert torch.equal(now[agent], then[agent])
    assert torch.equal(fused.steps, ref.steps)
    assert fused.steps.flatten().tolist() == [40.0, 14.0, 20.0]
    assert _relative(fused_params - start, ref_params - start) < 1e-4
    assert not torch.equal(fused_params, start)


def test_fused_adam_of_an_agent_does_not_depend_on_the_others():
    torch.manual_seed(1)
    start, grads = torch.randn(3, 64), [torch.randn(3, 64) for _ in range(10)]
    many, one = start.clone(), start[1:2].clone()
    adam_many, adam_one = StackedAdam(many, 1e-3, fused=True), StackedAdam(one, 1e-3, fused=True)
    for g in grads:
        adam_many.step(g, torch.ones(3, dtype=torch.bool))
        adam_one.step(g[1:2], torch.ones(1, dtype=torch.bool))
    assert torch.equal(many[1], one[0])


def test_one_round_of_updates_moves_the_weights_as_the_reference_does():
    def learner(kernels: str) -> DQNLearner:
        return DQNLearner(AgentConfig(memory_size=64, kernels=kernels), seeds=[3, 4])

    ref, fused = learner("reference"), learner("fused")
    assert torch.equal(ref.online.flat, fused.online.flat)  # the same initial networks
    g = torch.Generator().manual_seed(2)
    for i in range(40):
        grid, ego = _inputs(2, 1, seed=i)
        t = Transitions(
            grid=grid[:, 0],
            ego=ego[:, 0],
            action=torch.tensor([i % 3, (i + 1) % 3]),
            reward=torch.randn(2, generator=g),
            next_grid=grid[:, 0].roll(1, 1),
            next_ego=ego[:, 0],
            terminated=torch.tensor([False, i == 39]),
        )
        ref.store(t, [0, 1])
        fused.store(t, [0, 1])
    start = ref.online.flat.clone()
    loss_ref, loss_fused = ref.update([0, 1]), fused.update([0, 1])
    assert loss_ref.keys() == loss_fused.keys() == {0, 1}
    for agent in (0, 1):
        assert loss_fused[agent] == pytest.approx(loss_ref[agent], rel=1e-5)
    moved_ref, moved_fused = ref.online.flat - start, fused.online.flat - start
    assert moved_ref.abs().max() > 0
    assert _relative(moved_fused, moved_ref) < 1e-3


def _cfg(seed: int, network: str = "paper") -> Config:
    cfg = Config()
    cfg.env.lap_length_m, cfg.env.traffic_core = 150.0, "fast"
    cfg.agent.memory_size, cfg.agent.epsilon.decay = 500, 0.99
    cfg.agent.kernels = "fused"
    if network == "keras_as_run":
        cfg.agent.network = network
        cfg.agent.updates_per_decision, cfg.agent.update_batch = 16, 1
    cfg.train.episodes, cfg.train.checkpoint_every = 3, 1
    cfg.seed = seed
    return validate(cfg)


def _train(cfgs, resumes=None):
    checkpoints: dict[int, list[dict]] = {}

    def keep(agent, state, _records):
        buffer = io.BytesIO()
        torch.save(state, buffer)
        buffer.seek(0)
        checkpoints.setdefault(agent, []).append(torch.load(buffer, weights_only=True))

    learner, records, _ = train_dqn(cfgs, keep, resumes, progress=False)
    return learner, records, checkpoints


@pytest.mark.parametrize("network", ["paper", "keras_as_run"])
def test_fused_kernels_keep_a_seed_independent_of_k_and_resume_it_exactly(network):
    alone, (records,), checkpoints = _train([_cfg(5, network)])
    assert alone.updates[0] > 0
    shared, together, _ = _train([_cfg(s, network) for s in (4, 5, 6)])
    assert together[1] == records
    assert torch.equal(shared.online.flat[1], alone.online.flat[0])
    assert torch.equal(shared.adam.exp_avg_sq[1], alone.adam.exp_avg_sq[0])
    resumed, (again,), _ = _train([_cfg(5, network)], resumes=[checkpoints[0][0]])
    assert again == records
    assert torch.equal(resumed.online.flat[0], alone.online.flat[0])


def test_the_kernels_key_is_hashed_and_checked():
    reference = Config()
    fused = Config()
    fused.agent.kernels = "fused"
    assert config_hash(fused) != config_hash(reference)
    assert config_hash(fused, "test") != config_hash(reference, "test")
    bf16 = Config()
    bf16.agent.kernels, bf16.agent.precision = "fused", "bfloat16"
    with pytest.raises(ConfigError, match="agent.kernels"):
        validate(bf16)
    bogus = Config()
    bogus.agent.kernels = "turbo"
    with pytest.raises(ConfigError, match="agent.kernels"):
        validate(bogus)


def test_the_bench_reports_fused_kernels_beside_the_reference_and_sb3():
    from lcbench import bench

    def run(learner: str, agents: int, cpu_s: float) -> bench.BatchedThroughput:
        return bench.BatchedThroughput(
            learner, "paper", agents, 100 * agents, 100 * agents, 1, 16, cpu_s, cpu_s, {}, 0, 0, 0
        )

    peer = bench.PeerThroughput("x", 100, 100, 1.0, 1.0, 0.0, 0.0, 0.2, 1)
    results = [
        run("paper", 1, 1.0),
        run("paper", 5, 2.0),
        run("paper_fused", 5, 1.6),
        run("code", 1, 10.0),
        run("code_fused", 1, 5.0),
    ]
    lines = bench.format_kernels(results, peer)
    assert lines[0].startswith("Fused kernels (agent.kernels=fused")
    assert lines[1:] == [
        "  paper_fused (paper learner):",
        "    K=5: 312.5 agent-decisions per CPU-second, 1.25x reference at K=5,"
        " 3.12x reference at K=1, 3.12x SB3",
        "  code_fused (code learner):",
        "    K=1: 20.0 agent-decisions per CPU-second, 2.00x reference at K=1",
    ]
    assert bench.format_kernels(results[:2], peer) == []
    # the goals stay the reference kernels'
    goals = "\n".join(bench.format_goals(results, peer))
    assert "K=5 paper learner over SB3: 2.50x (goal >= 2.5x): met" in goals
