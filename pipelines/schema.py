"""Every structured-config schema of the entry points, registered in Hydra's ConfigStore here.

`lcbench_schema` (a run, `lcbench.config.Config`), `report_schema`, `reproduce_schema`,
`bench_schema`, `register_schema`, `anatomy_schema`, and the `reward` group: one option per
reward variant of `lcbench.env.reward.REWARD_VARIANTS`, so a variant needs no YAML file of its
own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore

from lcbench.anatomy import AnatomyConfig
from lcbench.config import Config
from lcbench.env.reward import REWARD_VARIANTS
from lcbench.names import REGISTERED_MODEL
from lcbench.report.build import ReportConfig
from lcbench.tracking.archive import ArchiveConfig


@dataclass
class ReproduceConfig:
    """`python -m pipelines.reproduce`: which sweeps, how many jobs, then the report."""

    # in this order: the paper's table first (its runs are the default world of the claims),
    # transfer after claims (its train runs are the paper table's and the claims' sumo world's)
    experiments: list[str] = field(
        default_factory=lambda: [
            "paper_table",
            "calibration",
            "one_at_a_time",
            "claims",
            "transfer",
            "reward_ablation",
            "precision",
            "claims_code",
        ]
    )
    jobs: int = -1  # parallel training jobs (joblib); -1: one per core
    seeds_per_job: int | None = None  # seeds trained together per job; None: all (cores busy)
    # a configuration's learning methods in one job (hydra.sweeper.pool); None: where that
    # still keeps every core busy
    pool_methods: bool | None = None
    launcher: str = "joblib"  # any conf/hydra/launcher option, e.g. submitit_slurm
    train_overrides: list[str] = field(default_factory=list)  # added to every sweep point
    # first, the committed results (results/runs) the store lacks: a clone resumes from them
    import_archive: bool = True
    archive_overrides: list[str] = field(default_factory=list)  # e.g. [dir=/tmp/runs]
    report: bool = True
    report_overrides: list[str] = field(default_factory=list)  # e.g. [out_dir=/tmp/report]
    timing_file: str | None = None  # null: <report out_dir>/reproduce_timing.json
    # the machine's speed before and after each stage, into the timing file (a few seconds
    # each): lcbench.bench.update_round_probe on the default run's learner
    probe: bool = True


@dataclass
class BenchConfig:
    """`python -m pipelines.bench` (`make bench`)."""

    seed: int = 0
    env: dict = field(default_factory=dict)  # LaneChange-v0 config overrides
    fast_decisions: int | None = None  # None: a full lap
    stock_decisions: int | None = None  # None: a full lap
    highway_decisions: int = 300
    p_change: float = 0.2  # share of decisions that ask for a lane change
    train_decisions: int = 300  # DQN training throughput: about this many decisions ...
    train_episodes: int = 2  # ... over this many (shortened) laps, checkpointed after each
    train_threads: int = 1  # torch threads of the training sections
    # batched training (train_dqn, K seeds in one process) and the SB3 peer
    batched_agents: list[int] = field(default_factory=lambda: [1, 3, 5])  # the K measured
    batched_decisions: int = 300  # per agent, the paper learner (agent defaults)
    code_decisions: int = 8  # per agent, the code learner (agent=original_code): ~0.5 s each
    warm_decisions: int = 60  # the unmeasured warm-up lap that fills the memories
    sb3_decisions: int = 300  # SB3's DQN, after as many warm-up decisions
    peer_rounds: int = 5  # SB3 and lcbench alternated this many times for the goals; 0: skipped
    peer_agents: list[int] = field(default_factory=lambda: [1, 5])  # the K of those rounds
    # fused against reference kernels in this many rounds of alternating training runs (as
    # many decisions as the batched section's), at each K of kernel_agents; 0: skipped
    kernel_rounds: int = 3
    kernel_agents: list[int] = field(default_factory=lambda: [1, 5])
    # the paper learner at the two K of each pair in this many rounds of alternating training
    # runs (pipelines.reproduce's POOLED_AGENTS is the K measured to pay); 0: skipped
    pool_rounds: int = 3
    pool_pairs: list[list[int]] = field(default_factory=lambda: [[3, 6], [5, 10]])


@dataclass
class RegisterConfig:
    """`python -m pipelines.register`: a train run's policy into MLflow's model registry."""

    run_id: str | None = None  # the FINISHED train run whose policy is registered (required)
    model_name: str = REGISTERED_MODEL
    tracking_uri: str | None = None  # null: $MLFLOW_TRACKING_URI, else the project's mlflow.db


def register() -> None:
    store = ConfigStore.instance()
    store.store(name="lcbench_schema", node=Config)
    store.store(name="report_schema", node=ReportConfig)
    store.store(name="reproduce_schema", node=ReproduceConfig)
    store.store(name="bench_schema", node=BenchConfig)
    store.store(name="archive_schema", node=ArchiveConfig)
    store.store(name="register_schema", node=RegisterConfig)
    store.store(name="anatomy_schema", node=AnatomyConfig)
    for variant in REWARD_VARIANTS:
        store.store(group="reward", name=variant, package="env", node={"reward": variant})


register()
