"""`make bench` at toy sizes: every section prints (the timings themselves are not asserted)."""

from __future__ import annotations

import re
import sys

import pytest

from lcbench import bench
from lcbench.agents.dqn import DQNLearner
from lcbench.agents.network import PARAMETERS, native_bfloat16
from lcbench.config import AgentConfig
from pipelines import bench as bench_pipeline

TINY = [
    "fast_decisions=15",
    "stock_decisions=5",
    "highway_decisions=5",
    "train_decisions=40",
    "train_episodes=2",
    "batched_agents=[1,2]",
    "batched_decisions=20",
    "code_decisions=2",
    "warm_decisions=40",
    "sb3_decisions=20",
    "kernel_agents=[1,2]",
    "kernel_rounds=2",
    "pool_pairs=[[1,2]]",
    "pool_rounds=2",
    "peer_rounds=2",
    "peer_agents=[1,2]",
]


@pytest.fixture(scope="module")
def bench_text() -> str:
    config = bench_pipeline.load_config(TINY)
    lines: list[str] = []
    bench_pipeline.run(config, out=lambda text: lines.extend(text.splitlines()))
    return "\n".join(lines)


def test_every_bench_section_prints(bench_text):
    text = bench_text
    for expected in (
        "lcbench/LaneChange-v0, traffic_core=fast",
        "lcbench/LaneChange-v0, traffic_core=highway_env",
        "highway-v0 (3 lanes",
        "Fast core over highway-v0",
        "Where the equal-traffic comparison is unfair",
        "DQN training (paper network and hyperparameters",
        "decisions per CPU-second",
        "per update (batch 16):",
        "simulation:",
        "acting, memories, bookkeeping",
        "gradient updates:",
        "checkpoints",
        "MLflow",
        "projected 100-episode paper run",
        "FLOP bound: 4 passes x 44.0 MFLOP",
        "the paper run at the bound",
        "Batched training (train_dqn: K seeds in one process",
        "paper learner (paper network; per decision 1 gradient step of 16 transitions",
        "code learner (keras_as_run network; per decision 16 gradient steps of 1 transition",
        "CPU ms per agent-decision by part, K=1 -> K=2:",
        "Goals (issue 11), by agent-decisions per CPU-second:",
        "K=1 paper learner over SB3",
        "K=5 paper learner over K=1 (batching's own gain): not measured\n",
        "K=5 paper learner over SB3: not measured (goal >= 2.5x)",
        "paper_bf16 learner (paper network, bfloat16 matrix products; per decision 1 gradient",
        "bfloat16 matrix products (agent.precision=bfloat16, an optional speed mode",
        "  this CPU has bfloat16 units" if native_bfloat16() else "  this CPU has no bfloat16",
        "paper_fused learner (paper network, fused kernels; per decision 1 gradient",
        "code_fused learner (keras_as_run network, fused kernels; per decision 16 gradient",
        "Fused kernels (agent.kernels=fused",
        "  paper_fused (paper learner):",
        "  code_fused (code learner):",
        "Fused against reference kernels in alternating training runs",
    ):
        assert expected in text, expected
    assert "nan" not in text.split("DQN training")[1]
    for learner in ("paper", "code"):
        block = text.split(f"{learner} learner (")[1]
        for k in (1, 2):
            assert re.search(rf"K={k}: \d+\.\d agent-decisions per CPU-second", block), k
        shares = re.search(r"CPU shares: (.*)", block).group(1)
        assert [s.split()[0] for s in shares.split(", ")] == list(bench.BATCHED_PARTS)
        assert "one agent's update round:" in block and "FLOP bound" in block
    assert "4 passes x 160.7 MFLOP" in text.split("code learner (")[1]  # the Keras network's
    precision = text.split("bfloat16 matrix products (agent.precision")[1]
    for k in (1, 2):
        assert re.search(
            rf"K={k}: \d+\.\d agent-decisions per CPU-second, \d+\.\d\dx float32 at K={k}",
            precision,
        )


def test_kernel_rounds_alternate_whole_training_runs_for_each_learner_and_k(bench_text):
    block = bench_text.split("Fused against reference kernels in alternating training runs")[1]
    assert "2 rounds in ABBA order" in block
    for learner in ("paper", "code"):
        for k in (1, 2):
            line = re.search(rf"{learner} learner K={k}: (.*)", block)
            assert line, (learner, k)
            found = re.fullmatch(
                r"reference (\S+) ms, fused (\S+) ms: (\S+)x \(rounds: (\S+), (\S+)\);"
                r" update (\S+)x",
                line.group(1),
            )
            assert found, line.group(1)
            reference, fused, median, first, second, update = (float(v) for v in found.groups())
            assert reference > 0 and fused > 0 and update > 0
            assert median == pytest.approx((first + second) / 2, abs=1.5e-3)  # two rounds


def test_more_agents_per_process_alternate_whole_training_runs(bench_text):
    block = bench_text.split("More agents per process, what pooling")[1]
    assert "2 rounds in ABBA order" in block
    line = re.search(r"paper learner: K=1 (\S+) ms, K=2 (\S+) ms: (\S+)x \(rounds: (.*)\)", block)
    assert line, block
    one, two, median = (float(line.group(i)) for i in (1, 2, 3))
    rounds = [float(x) for x in line.group(4).split(", ")]
    assert one > 0 and two > 0 and len(rounds) == 2
    assert median == pytest.approx(sum(rounds) / 2, abs=1.5e-3)


def test_agents_rounds_train_both_agent_counts_in_abba_order():
    base = bench_pipeline.learner_configs(bench_pipeline.load_config(TINY))["paper"]
    result = bench.agents_rounds(base, (1, 2), 2, 10, 0, 40)
    assert [list(r) for r in result.runs] == [[1, 2], [2, 1]]
    assert [[run.agents for run in r.values()] for r in result.runs] == [[1, 2], [2, 1]]
    assert bench.format_agents_rounds([]) == []


def test_kernel_rounds_train_both_kernels_in_abba_order():
    configs = bench_pipeline.learner_configs(bench_pipeline.load_config(TINY))
    result = bench.kernel_rounds(configs["paper"], configs["paper_fused"], 2, 3, 10, 0, "paper", 40)
    order = [list(r) for r in result.runs]
    assert order == [["reference", "fused"], ["fused", "reference"], ["reference", "fused"]]
    for r in result.runs:
        assert {kernels: run.kernels for kernels, run in r.items()} == {
            "reference": "reference",
            "fused": "fused",
        }
        assert all(run.agents == 2 and run.all_updated for run in r.values())
    per_decision = [{k: run.cpu_s / run.decisions for k, run in r.items()} for r in result.runs]
    assert result.ratios() == pytest.approx([r["fused"] / r["reference"] for r in per_decision])
    assert result.ratio() == sorted(result.ratios())[1]
    assert bench.format_kernel_rounds([]) == []


def test_the_sb3_peer_leaves_no_folder_behind(monkeypatch, tmp_path):
    pytest.importorskip("stable_baselines3")
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3's default logger writes
    base = bench_pipeline.learner_configs(bench_pipeline.load_config(TINY))["paper"]
    peer = bench.sb3_throughput(base, decisions=4, warm_decisions=16)
    assert peer.decisions == 4
    assert list(tmp_path.iterdir()) == []


def test_the_sb3_peer_prints_when_installed(bench_text):
    pytest.importorskip("stable_baselines3")
    peer = bench_text.split("SB3 peer (")[1]
    assert f"({PARAMETERS:,} parameters)" in peer  # lcbench's network, SB3's head an identity
    assert re.search(r"\d+\.\d decisions per CPU-second", peer)
    assert "simulation" in peer and "training step" in peer
    goal = r"K=1 paper learner over SB3 \(median of 2 rounds\): (\d+\.\d\d)x \(goal >= 1.3x\)"
    assert re.search(goal + ": (not )?met", peer)


def test_sb3_and_lcbench_alternate_in_rounds_and_the_goals_take_their_median(bench_text):
    pytest.importorskip("stable_baselines3")
    block = bench_text.split("SB3 and lcbench in 2 alternating rounds")[1].split("Goals")[0]
    rounds = re.findall(r"round (\d): SB3 (\S+), K=1 (\S+), K=2 (\S+)", block)
    assert [r[0] for r in rounds] == ["1", "2"]
    ratios = [float(k1.rstrip(",")) / float(sb3.rstrip(",")) for _, sb3, k1, _ in rounds]
    median = re.search(r"K=1 over SB3: median (\S+)x \(rounds: (\S+), (\S+)\)", block)
    assert [float(median.group(i)) for i in (2, 3)] == pytest.approx(ratios, abs=0.01)
    assert float(median.group(1)) == pytest.approx(sum(ratios) / 2, abs=0.01)
    goal = re.search(r"K=1 paper learner over SB3 \(median of 2 rounds\): (\S+)x", bench_text)
    assert goal.group(1) == median.group(1)


def test_the_measured_laps_explore_at_the_peers_held_rate():
    import dataclasses

    from lcbench.agents.epsilon import Epsilon
    from lcbench.config import validate

    cfg = bench_pipeline.learner_configs(bench_pipeline.load_config([]))["code"]  # staged
    rate = bench.peer_epsilon(cfg)
    assert 0.1 < rate < 0.4  # a paper run's mean, ~0.2
    held = bench._held_epsilon(cfg.agent, rate)
    validate(dataclasses.replace(cfg, agent=held))
    epsilon = Epsilon(held.epsilon)
    for episode in range(300):
        epsilon.after_round(episode)
    assert epsilon.current() == rate


def test_memory_grows_linearly_in_k(bench_text):
    for learner in ("paper", "code"):
        block = text = bench_text.split(f"{learner} learner (")[1].split(" learner (")[0]
        found = re.findall(r"learner tensors (\d+\.\d) MB \((\d+\.\d) MB per agent", text)
        assert len(found) == 2, block
        (one, per_one), (two, per_two) = (tuple(map(float, f)) for f in found)
        assert per_one == per_two == one and two == pytest.approx(2 * one, abs=0.11)
        assert "MB more per agent than K=1)" in text  # the process's RSS, printed (not asserted)


def test_learner_tensor_bytes_are_linear_in_k():
    cfg = AgentConfig(memory_size=1000)
    sizes = [bench.learner_tensor_bytes(DQNLearner(cfg, list(range(k)))) for k in (1, 2, 5)]
    assert sizes[1] == 2 * sizes[0] and sizes[2] == 5 * sizes[0]
    # parameters, target and two Adam moments (float32) and two memories of 1000 transitions
    assert sizes[0] > 4 * 4 * PARAMETERS + 2 * 1000 * (2 * 138 * 4)


def test_without_sb3_the_peer_is_one_line_saying_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import fails
    cfg = bench_pipeline.learner_configs(bench_pipeline.load_config([]))["paper"]
    peer = bench.sb3_throughput(cfg, decisions=5)
    assert peer is None
    lines = bench.format_peer(peer)
    assert len(lines) == 1 and lines[0].startswith("SB3 peer: skipped")
    assert "pip install 'stable-baselines3" in lines[0]
    goals = "\n".join(bench.format_goals([], peer))
    assert "K=1 paper learner over SB3: not measured (goal >= 1.3x)" in goals


def test_goals_say_met_or_not_met():
    def run(learner: str, agents: int, cpu_s: float) -> bench.BatchedThroughput:
        return bench.BatchedThroughput(
            learner, "paper", agents, 100 * agents, 100 * agents, 1, 16, cpu_s, cpu_s, {}, 0, 0, 0
        )

    peer = bench.PeerThroughput("x", 100, 100, 1.0, 1.0, 0.0, 0.0, 0.2, PARAMETERS)
    results = [run("paper", 1, 0.5), run("paper", 5, 0.5), run("code", 1, 1.0), run("code", 5, 4.0)]
    lines = "\n".join(bench.format_goals(results, peer))
    assert "K=1 paper learner over SB3: 2.00x (goal >= 1.3x): met" in lines
    assert "K=5 paper learner over K=1 (batching's own gain): 5.00x\n" in lines
    assert "K=5 paper learner over SB3: 10.00x (goal >= 2.5x): met" in lines
    assert "K=5 code learner over K=1: 1.25x (goal >= 4.0x): not met" in lines
    rounds = bench.PeerRounds(
        [{"sb3": 100.0, ("paper", 1): r, ("paper", 5): 3 * r} for r in (100.0, 120.0, 200.0)]
    )
    lines = "\n".join(bench.format_goals(results, peer, rounds))
    assert "K=1 paper learner over SB3 (median of 3 rounds): 1.20x (goal >= 1.3x): not met" in lines
    assert "K=5 paper learner over SB3 (median of 3 rounds): 3.60x (goal >= 2.5x): met" in lines
    assert "K=5 paper learner over K=1 (batching's own gain): 5.00x\n" in lines  # not rounds'


def test_flop_count_of_the_paper_network():
    # per transition, valid convolutions over the 45 x 3 grid: conv1 (4, 2) 42 x 2 x 64 outputs
    # of 8 MACs, conv2 (4, 2) 39 x 1 x 64 of 64 x 8, conv3 (1, 1) 39 x 1 x 3 of 64, then the
    # head on the 117 + 3 flatten
    per = 42 * 2 * 64 * 8 + 39 * 64 * 512 + 39 * 3 * 64 + (120 * 256 + 256 * 64 + 64 * 3)
    assert per == 43_008 + 1_277_952 + 7_488 + 47_296
    assert bench.forward_flop(16) == 2.0 * 16 * per == 44_023_808.0  # issue 4's ~45 MFLOP
    assert bench.forward_flop(1) == 2.0 * per


def test_flop_count_of_the_keras_network():
    # per transition: conv1 43,008 + conv2 2,561,024 + conv3 480,192 + head 1,937,920 MACs
    per = 43_008 + 61 * 41 * 64 * 16 + 61 * 41 * 3 * 64 + (7_506 * 256 + 256 * 64 + 64 * 3)
    assert bench.forward_flop(16, "keras_as_run") == 2.0 * 16 * per


def test_update_round_probe_times_each_block_per_agent_and_restores_the_threads(monkeypatch):
    import torch

    clock = iter(range(0, 1000, 3))  # each block of rounds takes 3 s of "CPU"
    monkeypatch.setattr(bench.time, "process_time", lambda: next(clock))
    threads = torch.get_num_threads()
    ms = bench.update_round_probe(AgentConfig(), agents=2, blocks=3, rounds=2, threads=1)
    assert ms == pytest.approx(3e3 / 2 / 2)  # 3 s over 2 rounds of 2 agents
    assert torch.get_num_threads() == threads


def test_the_bench_probes_the_machine_at_its_start_and_end(bench_text):
    found = re.findall(
        r"Machine probe at the (start|end) .*: (\d+\.\d\d) ms CPU per agent", bench_text
    )
    assert [when for when, _ in found] == ["start", "end"]
    assert all(float(ms) > 0 for _, ms in found)
