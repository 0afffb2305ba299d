"""Typed configuration of a run: plain dataclasses, no Hydra; each default written once here.

The pipelines register `Config` as Hydra's structured config (so a typo or a value of the wrong
type fails at composition) and hand the library `OmegaConf.to_object(cfg)`, a `Config`.
`validate` is the one check of the values: every number finite and within the bounds its field
declares (`lcbench.checks`), names that become paths safe, and the few rules that tie two keys
together. Each refusal is a one-line `ConfigError` naming the dotted key.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field

from lcbench.checks import check_fields, choice, fail, number
from lcbench.env.config import TRAFFIC_CORES, EnvConfig, check_env_config
from lcbench.errors import ConfigError
from lcbench.names import KERNELS, LEARNING_METHODS, METHODS, NETWORKS, PRECISIONS

EPSILON_SCHEDULES = ("report", "staged")
DEVICES = ("cpu", "cuda")
MAX_SEED = 2**32 - 1
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,99}$")
"""Experiment names become MLflow experiments and artifact folders: no separators, no '..'."""


@dataclass
class EpsilonConfig:
    """`report`: start x decay**rounds, floored; `staged`: the published code's, step by step,
    with (until episode, value) stages of the decay and the floor (`lcbench.agents.epsilon`)."""

    schedule: str = choice("report", EPSILON_SCHEDULES)
    start: float = number(1.0, 0.0, 1.0)
    decay: float = number(0.99985, 0.0, 1.0, open_low=True, doc="per round of updates")
    floor: float = number(0.03, 0.0, 1.0)
    staged_decays: list[list[float]] = field(default_factory=lambda: [[5.0, 0.9]])
    staged_floors: list[list[float]] = field(default_factory=lambda: [[40.0, 0.3], [70.0, 0.1]])


@dataclass
class AgentConfig:
    """The paper's DQN table (docs/paper.md)."""

    lr: float = number(0.00025, 0.0, 1.0, open_low=True, doc="Adam's learning rate")
    gamma: float = number(0.9, 0.0, 0.9999, doc="discount")
    batch_size: int = number(16, 1, 4096, doc="transitions drawn per decision (8 + 8)")
    updates_per_decision: int = number(1, 1, 4096, doc="gradient steps over that draw")
    update_batch: int | None = None  # transitions per step; None: batch_size / updates
    two_memories: bool = True
    memory_size: int = number(20_000, 1, 10_000_000, doc="transitions per memory")
    target_update_every: int = number(10, 1, 1_000_000, doc="rounds between target copies")
    network: str = choice("paper", NETWORKS)  # keras_as_run: as the published code built it
    # bfloat16: the network's matrix products in bfloat16 (parameters, Adam and the loss stay
    # float32), an optional speed mode for CPUs with bf16 units; never the reference's
    precision: str = choice("float32", PRECISIONS)
    # fused: the paper network's conv2 as one product over rows and torch's fused Adam, other
    # rounding, never the reference's; measured 1.5-2x faster for the code learner, ~7.5%
    # off the paper learner's K = 5 update round (README, Speed)
    kernels: str = choice("reference", KERNELS)
    epsilon: EpsilonConfig = field(default_factory=EpsilonConfig)


@dataclass
class MethodConfig:
    name: str = choice("dqn", METHODS)


@dataclass
class TrainConfig:
    episodes: int = number(100, 1, 100_000)
    checkpoint_every: int = number(5, 1, 100_000, doc="episodes; metrics logged with them")
    test_after: bool = True  # the train pipeline runs the test stage right after training
    restart: bool = False  # a run to resume without a usable checkpoint: start anew, not refuse


@dataclass
class TestConfig:
    episodes: int = number(10, 1, 10_000)
    video: bool = False  # log a GIF of the first test lap as an artifact of the test run
    video_seconds: float = number(30.0, 0.0, 3600.0, open_low=True, doc="simulated seconds")
    video_fps: int = number(15, 1, 60, doc="frames per simulated second")
    train_run_id: str | None = None  # evaluate this train run instead of the one found by hash
    traffic_core: str | None = None  # test in this traffic core (a transfer); None: the run's


@dataclass
class TrackingConfig:
    uri: str | None = None  # None: $MLFLOW_TRACKING_URI, else sqlite:///<project>/mlflow.db
    experiment: str = "lcbench"
    skip_finished: bool = True  # a finished run with the same config hash is not run again
    # a finished train run whose config differs only in reward terms that never fired in its
    # training is this config's run too (the same rewards, so the same run bit for bit):
    # copied as its own run, tagged, instead of trained again (`lcbench.stages.train`)
    reuse_equal_rewards: bool = True
    parent_run_id: str | None = None  # the run's parent in MLflow: a sweep sets its own run


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    method: MethodConfig = field(default_factory=MethodConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    test: TestConfig = field(default_factory=TestConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    seed: int = number(0, 0, MAX_SEED)
    seeds: list[int] = field(default_factory=list)  # train these seeds together (each a run)
    # Other configurations whose seeds train in this job too, each as one override of this one
    # ("method=rule_dqn"): the sweeper's pooled jobs (hydra.sweeper.pool); the pipeline composes
    # them, `pool_mismatch` says which may share a job.
    pool: list[str] = field(default_factory=list)
    threads: int = number(1, 1, 256, doc="torch threads of one job")
    device: str = choice("cpu", DEVICES)  # where the learner's tensors live
    progress: bool = True
    experiment_name: str = "adhoc"
    world_name: str = "default"  # which named world (conf/world/) the run belongs to: a label


def check_name(key: str, value: str) -> None:
    if not isinstance(value, str) or not NAME_PATTERN.match(value) or ".." in value:
        fail(key, value, "expected a name of letters, digits, '_', '-', '.' (at most 100)")


def check_device(device: str) -> None:
    """cuda only where torch sees a GPU (torch is imported only to ask)."""
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            fail("device", device, "torch sees no CUDA device here (torch.cuda.is_available())")


def validate(cfg: Config) -> Config:
    """Refuse, in one line naming the key, any value a run cannot be made with."""
    for part in ("agent", "method", "train", "test", "tracking"):
        check_fields(getattr(cfg, part), f"{part}.")
    check_fields(cfg, recurse=False)  # seed, threads, device; env below, with its cross-key rules
    check_device(cfg.device)
    agent = cfg.agent
    if agent.two_memories and agent.batch_size % 2:
        fail("agent.batch_size", agent.batch_size, "must be even with two memories (8 + 8)")
    steps = agent.updates_per_decision
    if agent.batch_size % steps:
        fail("agent.updates_per_decision", steps, "must divide agent.batch_size")
    if agent.update_batch is not None and agent.update_batch * steps != agent.batch_size:
        fail(
            "agent.update_batch",
            agent.update_batch,
            "times agent.updates_per_decision must equal agent.batch_size",
        )
    for key in ("staged_decays", "staged_floors"):
        for stage in getattr(agent.epsilon, key):
            finite = len(stage) == 2 and all(math.isfinite(v) for v in stage)
            if not finite or not 0 <= stage[1] <= 1 or not 0 <= stage[0] <= 100_000:
                fail(
                    f"agent.epsilon.{key}",
                    stage,
                    "expected [until episode in 0 .. 100000, value in [0, 1]]",
                )
    if agent.kernels == "fused" and agent.precision != "float32":
        fail("agent.kernels", agent.kernels, "fused kernels are float32 only (agent.precision)")
    if agent.memory_size < agent.batch_size:
        fail("agent.memory_size", agent.memory_size, "smaller than a batch")
    if agent.epsilon.floor > agent.epsilon.start:
        fail("agent.epsilon.floor", agent.epsilon.floor, "must not exceed agent.epsilon.start")
    for seed in cfg.seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            fail("seeds", cfg.seeds, f"expected seeds in [0, {MAX_SEED}]")
    if len(set(cfg.seeds)) != len(cfg.seeds):
        fail("seeds", cfg.seeds, "a seed appears twice")
    for member in cfg.pool:
        if not isinstance(member, str) or not re.fullmatch(r"[\w.]+=\S+", member):
            fail("pool", cfg.pool, "expected overrides of one key each, such as 'method=rule_dqn'")
    check_name("tracking.experiment", cfg.tracking.experiment)
    if cfg.tracking.parent_run_id is not None:
        check_name("tracking.parent_run_id", cfg.tracking.parent_run_id)
    check_name("experiment_name", cfg.experiment_name)
    check_name("world_name", cfg.world_name)
    check_env_config(cfg.env, "env.")
    core = cfg.test.traffic_core
    if core is not None:
        if core not in TRAFFIC_CORES:
            fail("test.traffic_core", core, f"expected null or one of {', '.join(TRAFFIC_CORES)}")
        try:
            check_env_config(env_under_test(cfg), "env.")
        except ConfigError as exc:
            raise ConfigError(f"test.traffic_core={core!r}: {exc}") from None
    return cfg


def transfer_core(cfg: Config) -> str | None:
    """The traffic core of a transfer test (`test.traffic_core` when it is not the one the run
    trained in), else None: a test in the training core, however it is written."""
    core = cfg.test.traffic_core
    return core if core is not None and core != cfg.env.traffic_core else None


def env_under_test(cfg: Config) -> EnvConfig:
    """The env the test stage drives: the run's, with the traffic of `test.traffic_core`."""
    core = transfer_core(cfg)
    return cfg.env if core is None else dataclasses.replace(cfg.env, traffic_core=core)


# What the agents of one job may differ in besides their seed: their method (among the
# learning ones: one learner, then greedy test laps for all) and the ego's side of the env
# (its reward and the rule filter on its lane changes). Everything else is the job's: one
# learner trains them all and one traffic core moves their laps on one road.
POOLED_ENV_FIELDS = ("reward", "reward_overrides", "rules")


def pool_mismatch(cfgs: list[Config]) -> str | None:
    """Why `cfgs` cannot be the agents of one job (the first key they differ in that a job's
    agents share, as one line), or None."""
    first = cfgs[0]
    for cfg in cfgs[1:]:
        for f in dataclasses.fields(Config):
            if f.name in ("seed", "seeds", "pool", "method", "env"):
                continue
            if getattr(cfg, f.name) != getattr(first, f.name):
                return f"the agents of one job share {f.name}; these differ in it"
        for f in dataclasses.fields(EnvConfig):
            if f.name not in POOLED_ENV_FIELDS and getattr(cfg.env, f.name) != getattr(
                first.env, f.name
            ):
                return f"the agents of one job share env.{f.name}; these differ in it"
        learning = {cfg.method.name, first.method.name} <= set(LEARNING_METHODS)
        if cfg.method.name != first.method.name and not learning:
            return "the agents of one job share a method unless all learn; these differ in it"
    return None


def per_seed(cfg: Config) -> list[Config]:
    """The config of each run a job makes: one per seed of `seeds` (or just `seed`)."""
    return [dataclasses.replace(cfg, seed=s, seeds=[], pool=[]) for s in (cfg.seeds or [cfg.seed])]


__all__ = [
    "AgentConfig",
    "Config",
    "ConfigError",
    "EnvConfig",
    "EpsilonConfig",
    "MethodConfig",
    "TestConfig",
    "TrackingConfig",
    "TrainConfig",
    "env_under_test",
    "per_seed",
    "pool_mismatch",
    "transfer_core",
    "validate",
]
