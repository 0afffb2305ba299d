"""`make bench` at toy sizes: every section prints (the timings themselves are not asserted)."""

from __future__ import annotations

from lcbench import bench
from pipelines import bench as bench_pipeline


def test_every_bench_section_prints():
    config = bench_pipeline.load_config(
        [
            "fast_decisions=15",
            "stock_decisions=5",
            "highway_decisions=5",
            "train_decisions=40",
            "train_episodes=2",
        ]
    )
    lines: list[str] = []
    bench_pipeline.run(config, out=lambda text: lines.extend(text.splitlines()))
    text = "\n".join(lines)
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
    ):
        assert expected in text, expected
    assert "nan" not in text.split("DQN training")[1]


def test_flop_count_of_the_paper_network():
    assert 43e6 < bench.forward_flop(16) < 46e6  # issue 4's ~45 MFLOP per forward pass
