"""`python -m pipelines.bench` (`make bench`): environment and training throughput here.

Measured in one run, printed as each part finishes:
- at the start and again at the end, the machine probe (`lcbench.bench.update_round_probe`, the
  unit `make reproduce`'s timing file records around each sweep): how far the machine's speed
  drifted over the bench;
- a full lap of lcbench/LaneChange-v0 at the default density with the fast traffic core, the
  same with the SUMO core (as many decisions as the fast core's line: `fast_decisions`) beside
  it, the same with the stock (highway-env) core, and stock highway-v0 with the same lanes,
  vehicle count and simulation frequency; then the ratios and where the comparison is unfair;
- a short DQN training stage (TorchRL, a temp SQLite MLflow store) with its rates, per-update
  cost, time shares and the projected 100-episode paper run;
- batched training (issue 11): `train_dqn`, the engine of every train job, with K seeds in one
  process for each K of `batched_agents` (1 is today's single-seed path), with the paper
  learner (agent defaults; `batched_decisions` per agent) and the published code's
  (agent=original_code: 16 single-transition steps per decision, the Keras network; slow, so
  `code_decisions` per agent), each after an unmeasured warm-up lap that fills the memories,
  exploring at the peer's held rate (a paper run's mean ε, as SB3 below): agent-decisions
  per CPU-second, CPU shares by part (simulation, acting, memory, update, checkpoint, other),
  one agent's update round against its FLOP bound, and memory per K (the learner's tensors,
  linear in K, and the process's RSS);
- the peer: Stable-Baselines3's DQN with lcbench's network on the same env and
  hyperparameters (`sb3_decisions`), timed the same way; one line saying it is skipped where
  stable_baselines3 is not installed (it is in the dev extra);
- SB3 and lcbench's paper learner at each K of `peer_agents` again, in `peer_rounds`
  alternating rounds (both explore at the same held rate, a paper run's mean, so they drive
  alike): the ratio of sections run minutes apart moves with the machine's drift, the median
  of the rounds' ratios much less;
- the ratios against issue 11's goals, each met or not (those against SB3 from the rounds);
- the paper learner with its matrix products in bfloat16 (`agent.precision=bfloat16`), beside
  float32 at each K: an optional speed mode, reported apart (no goal counts it);
- both learners with `agent.kernels=fused` beside their reference kernels at each K (and the
  paper learner's beside SB3): float32 with other rounding, reported apart from the goals;
  then the same two pairs in `kernel_rounds` rounds of alternating training runs at each K of
  `kernel_agents`, which a few percent can be read from: the sections above run minutes
  apart, and this machine's speed drifts between them (whole runs, not update rounds back to
  back, which keep the caches warm and misjudged changes before);
- the paper learner at the two K of each pair of `pool_pairs` in `pool_rounds` rounds of
  alternating training runs: whether more agents per process cost less per agent-decision,
  which `make reproduce`'s pooling of configurations into jobs of up to 6 agents rests on.
Everything it measures is `lcbench.bench`. CPU time is this process's (time.process_time): on a
shared machine the steadier figure; wall time is printed beside it.

    python -m pipelines.bench                                  # everything (a few minutes)
    python -m pipelines.bench stock_decisions=60 highway_decisions=100 code_decisions=4

Overrides are Hydra's, checked against `BenchConfig`; the bench leaves no files (the training
section's MLflow store lives in a temp dir, the batched section's checkpoints in memory).
"""

from __future__ import annotations

import platform
import sys

from omegaconf import OmegaConf

from lcbench import bench
from lcbench.agents.network import native_bfloat16
from lcbench.config import Config
from lcbench.env import EnvConfig
from pipelines._common import BadInput, command, compose_config, precheck, to_config
from pipelines.schema import BenchConfig


def load_config(overrides: list[str]) -> BenchConfig:
    return typed(compose_config("bench_schema", overrides))


def typed(cfg) -> BenchConfig:
    """The bench's config, refused in one line where a later section would fail on it."""
    c: BenchConfig = OmegaConf.to_object(cfg)
    for name in ("batched_agents", "peer_agents", "kernel_agents"):
        if any(k < 1 for k in getattr(c, name)):
            raise BadInput(f"{name}: every K must be >= 1, got {getattr(c, name)}")
    if any(len(pair) != 2 or min(pair) < 1 for pair in c.pool_pairs):
        raise BadInput(f"pool_pairs: each must be two K >= 1, e.g. [[3,6]], got {c.pool_pairs}")
    return c


def run(c: BenchConfig, out=print) -> None:
    """Measure and print, each part as soon as it is measured."""
    env = dict(c.env)
    out(f"lcbench bench on {platform.machine()}, Python {platform.python_version()}, one process")
    learners = learner_configs(c)

    def probe(when: str) -> None:
        ms = bench.update_round_probe(learners["paper"].agent, threads=c.train_threads)
        out(bench.format_probe(ms, when))

    probe("start")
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
    out(
        "Batched training (train_dqn: K seeds in one process, one thread; agent-decisions per"
        " CPU-second = total CPU seconds / (K x decisions); CPU time by time.process_time):"
    )
    batched = []
    decisions = {"paper": c.batched_decisions, "code": c.code_decisions}  # per agent, by learner
    decisions |= {bench.BF16_LEARNER: c.batched_decisions}
    decisions |= {fused: decisions[base] for fused, base in bench.FUSED_LEARNERS.items()}
    for name, each in decisions.items():
        runs = [
            bench.batched_training(learners[name], k, each, c.seed, name, c.warm_decisions)
            for k in c.batched_agents
        ]
        out("\n".join(bench.format_batched(runs)))
        batched += runs
    peer = bench.sb3_throughput(learners["paper"], c.sb3_decisions, c.seed, c.warm_decisions)
    out("\n".join(bench.format_peer(peer)))
    rounds = bench.peer_rounds(
        learners["paper"],
        c.peer_rounds,
        c.peer_agents,
        c.batched_decisions,
        c.sb3_decisions,
        c.seed,
        c.warm_decisions,
    )
    out("\n".join(bench.format_peer_rounds(rounds)))
    out("\n".join(bench.format_goals(batched, peer, rounds)))
    out("\n".join(bench.format_precision(batched, native_bfloat16())))
    out("\n".join(bench.format_kernels(batched, peer)))
    kernels = [
        bench.kernel_rounds(
            learners[base],
            learners[fused],
            k,
            c.kernel_rounds,
            decisions[base],
            c.seed,
            base,
            c.warm_decisions,
        )
        for fused, base in bench.FUSED_LEARNERS.items()
        for k in (c.kernel_agents if c.kernel_rounds > 0 else [])
    ]
    out("\n".join(bench.format_kernel_rounds(kernels)))
    pooled = [
        bench.agents_rounds(
            learners["paper"],
            tuple(pair),
            c.pool_rounds,
            c.batched_decisions,
            c.seed,
            c.warm_decisions,
        )
        for pair in (c.pool_pairs if c.pool_rounds > 0 else [])
    ]
    out("\n".join(bench.format_agents_rounds(pooled)))
    probe("end")


def learner_configs(c: BenchConfig) -> dict[str, Config]:
    """The runs the batched section trains: the default world with the paper learner (agent
    defaults), with the published code's (conf/agent/original_code.yaml), with the paper
    learner's matrix products in bfloat16 and both with fused kernels (reported apart),
    composed as the train entry point composes them, with the bench's env overrides."""
    out = {}
    agents = {"paper": "dqn_paper", "code": "original_code"}
    for name, agent, extra in (
        ("paper", agents["paper"], []),
        ("code", agents["code"], []),
        (bench.BF16_LEARNER, agents["paper"], ["agent.precision=bfloat16"]),
        *(
            (fused, agents[base], ["agent.kernels=fused"])
            for fused, base in bench.FUSED_LEARNERS.items()
        ),
    ):
        overrides = [f"agent={agent}", f"threads={c.train_threads}", "progress=false", *extra]
        cfg = to_config(compose_config("config", overrides))
        cfg.env = EnvConfig.from_dict({**cfg.env.as_dict(), **dict(c.env)})
        out[name] = cfg
    return out


@command("lcbench-bench")
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    precheck(argv, "bench_schema", typed)
    run(load_config(argv), out=lambda text: print(text, flush=True))


if __name__ == "__main__":
    main()
