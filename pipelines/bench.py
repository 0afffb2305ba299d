"""`python -m pipelines.bench` (`make bench`): environment and training throughput here.

Measured in one run, printed as each part finishes: a full lap of lcbench/LaneChange-v0 at the
default density with the fast traffic core, the same with the SUMO core (as many decisions as
the fast core's line: `fast_decisions`) beside it, the same with the stock (highway-env) core, and
stock highway-v0 with the same lanes, vehicle count and simulation frequency; then the ratios
and where the comparison is unfair; then a short DQN training stage (TorchRL, a temp SQLite
MLflow store) with its rates, per-update cost, time shares and the projected 100-episode paper
run. Everything it measures is `lcbench.bench`.

    python -m pipelines.bench                                  # full laps (~1.5 min in all)
    python -m pipelines.bench stock_decisions=60 highway_decisions=100   # quicker

Overrides are Hydra's, checked against `BenchConfig`; the bench leaves no files (the training
section's MLflow store lives in a temp dir).
"""

from __future__ import annotations

import platform
import sys

from omegaconf import OmegaConf

from lcbench import bench
from pipelines._common import compose_config, precheck
from pipelines.schema import BenchConfig


def load_config(overrides: list[str]) -> BenchConfig:
    return OmegaConf.to_object(compose_config("bench_schema", overrides))


def run(c: BenchConfig, out=print) -> None:
    """Measure and print, each part as soon as it is measured."""
    env = dict(c.env)
    out(f"lcbench bench on {platform.machine()}, Python {platform.python_version()}, one process")
    fast = bench.lap_throughput("fast", c.seed, env, c.fast_decisions, c.p_change)
    out("\n".join(bench.format_result(fast)))
    sumo = bench.lap_throughput("sumo", c.seed, env, c.fast_decisions, c.p_change)
    out("\n".join(bench.format_result(sumo)))
    out("\n".join(bench.format_sumo(fast, sumo)))
    stock = bench.lap_throughput("highway_env", c.seed, env, c.stock_decisions, c.p_change)
    out("\n".join(bench.format_result(stock)))
    highway = bench.highway_v0_throughput(bench.vehicles_count(env), c.highway_decisions, c.seed)
    out("\n".join(bench.format_result(highway)))
    out("\n".join(bench.format_comparison(fast, stock, highway)))
    training = bench.training_throughput(
        c.train_decisions, c.seed, env, c.train_episodes, c.train_threads
    )
    out("\n".join(bench.format_training(training)))


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    precheck(argv, "bench_schema", OmegaConf.to_object)
    run(load_config(argv), out=lambda text: print(text, flush=True))


if __name__ == "__main__":
    main()
