"""`python -m pipelines.bench` (`make bench`): environment throughput on this machine.

Measured in one run, printed as each part finishes: a full lap of lcbench/LaneChange-v0 at the
default density with the fast traffic core, the same with the stock (highway-env) core, and
stock highway-v0 with the same lanes, vehicle count and simulation frequency; then the ratios
and where the comparison is unfair. Everything it measures is `lcbench.bench`.

    python -m pipelines.bench                       # full laps (the stock lap takes ~1 min)
    python -m pipelines.bench stock_decisions=60 highway_decisions=100   # quicker
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from lcbench import bench


@dataclass
class BenchConfig:
    seed: int = 0
    env: dict = field(default_factory=dict)  # LaneChange-v0 config overrides
    fast_decisions: int | None = None  # None: a full lap
    stock_decisions: int | None = None  # None: a full lap
    highway_decisions: int = 300
    p_change: float = 0.2  # share of decisions that ask for a lane change


ConfigStore.instance().store(name="bench_schema", node=BenchConfig)


def _print(lines: list[str]) -> None:
    print("\n".join(lines), flush=True)


@hydra.main(version_base="1.3", config_path=None, config_name="bench_schema")
def main(cfg) -> None:
    c: BenchConfig = OmegaConf.to_object(cfg)
    env = dict(c.env)
    print(f"lcbench bench on {platform.machine()}, Python {platform.python_version()}, one core")
    fast = bench.lap_throughput("fast", c.seed, env, c.fast_decisions, c.p_change)
    _print(bench.format_result(fast))
    stock = bench.lap_throughput("highway_env", c.seed, env, c.stock_decisions, c.p_change)
    _print(bench.format_result(stock))
    count = bench.vehicles_count(env)
    highway = bench.highway_v0_throughput(count, c.highway_decisions, c.seed)
    _print(bench.format_result(highway))
    _print(bench.format_comparison(fast, stock, highway))


if __name__ == "__main__":
    main()
