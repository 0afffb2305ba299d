"""lcbench's sweeper: the basic sweeper with the seeds of a configuration grouped into jobs (the
grouping changes nothing a run computes), launched longest first by lcbench.cost's estimate."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys

import pytest
from conftest import REPO
from mlflow.tracking import MlflowClient

from hydra_plugins.lcbench_sweeper.grouped_sweeper import group_seeds
from lcbench import cost
from lcbench.config import AgentConfig, Config, MethodConfig, TrainConfig
from lcbench.env.config import TRAFFIC_CORES, EnvConfig
from lcbench.names import NETWORKS
from lcbench.tracking.archive import read_archive
from pipelines.reproduce import pooled_methods, seeds_per_job, sweep_command
from pipelines.schema import ReproduceConfig

JOBS = [
    ["method=dqn", "seed=0"],
    ["method=dqn", "seed=1"],
    ["method=dqn", "seed=2"],
    ["method=mobil", "seed=0"],
    ["method=mobil", "seed=1"],
    ["method=mobil", "seed=2"],
]


def test_one_seed_per_job_is_the_basic_sweep():
    assert group_seeds(JOBS, 1) == JOBS


def test_seeds_of_a_configuration_share_jobs_in_order():
    assert group_seeds(JOBS, 2) == [
        ["method=dqn", "seed=0", "seeds=[0,1]"],
        ["method=dqn", "seed=2", "seeds=[2]"],
        ["method=mobil", "seed=0", "seeds=[0,1]"],
        ["method=mobil", "seed=2", "seeds=[2]"],
    ]
    assert group_seeds(JOBS, 0) == [
        ["method=dqn", "seed=0", "seeds=[0,1,2]"],
        ["method=mobil", "seed=0", "seeds=[0,1,2]"],
    ]
    assert group_seeds([["method=dqn"], ["method=mobil"]], 0) == [["method=dqn"], ["method=mobil"]]


def test_pooled_configurations_share_jobs_with_their_seeds():
    ablation = [
        [f"reward={r}", f"method={m}", f"seed={s}"]
        for r in ("paper", "speed_only")
        for m in ("dqn", "rule_dqn", "mobil")
        for s in (0, 1, 2)
    ]
    pool = ["method=dqn", "method=rule_dqn"]
    assert group_seeds(ablation, 0, pool) == [
        ["reward=paper", "method=dqn", "seed=0", "seeds=[0,1,2]", "pool=['method=rule_dqn']"],
        ["reward=paper", "method=mobil", "seed=0", "seeds=[0,1,2]"],
        ["reward=speed_only", "method=dqn", "seed=0", "seeds=[0,1,2]", "pool=['method=rule_dqn']"],
        ["reward=speed_only", "method=mobil", "seed=0", "seeds=[0,1,2]"],
    ]
    assert group_seeds(ablation[:6], 2, pool) == [
        ["reward=paper", "method=dqn", "seed=0", "seeds=[0,1]", "pool=['method=rule_dqn']"],
        ["reward=paper", "method=dqn", "seed=2", "seeds=[2]", "pool=['method=rule_dqn']"],
    ]
    # other seeds per configuration: not pooled
    uneven = [
        ["method=dqn", "seed=0"],
        ["method=rule_dqn", "seed=0"],
        ["method=rule_dqn", "seed=1"],
    ]
    assert group_seeds(uneven, 0, pool) == [
        ["method=dqn", "seed=0", "seeds=[0]"],
        ["method=rule_dqn", "seed=0", "seeds=[0,1]"],
    ]
    assert group_seeds(JOBS, 0, []) == group_seeds(JOBS, 0)


def test_reproduce_keeps_every_core_busy():
    # paper_table: 2 learning methods x 5 seeds; on 2 cores, one job per method with all seeds
    assert seeds_per_job("paper_table", 2) == 5
    assert seeds_per_job("paper_table", 4) == 3  # 10 runs over 4 cores: 4 jobs of <= 3 seeds
    assert seeds_per_job("reward_ablation", 2) == 3  # 12 configurations: all 3 seeds each
    assert seeds_per_job("precision", 2) == 5  # bfloat16's two methods: one job of 5 each
    # reward_ablation: 6 rewards x 2 methods; pooled, 6 jobs of both methods' 3 seeds each
    assert pooled_methods("reward_ablation", 2) == ["dqn", "rule_dqn"]
    assert pooled_methods("paper_table", 2) == []  # pooled, one job for two cores
    assert pooled_methods("reward_ablation", 8) == []
    command = sweep_command(ReproduceConfig(jobs=2), "reward_ablation")
    assert "hydra.sweeper.pool=['method=dqn','method=rule_dqn']" in command
    assert not any("pool" in a for a in sweep_command(ReproduceConfig(jobs=2), "paper_table"))
    never = sweep_command(ReproduceConfig(jobs=2, pool_methods=False), "reward_ablation")
    assert not any("pool" in a for a in never)


def _sweep(tmp_path, name: str, *extra: str, method: str = "dqn", test: bool = False):
    uri = f"sqlite:///{tmp_path / name / 'mlflow.db'}"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipelines.train",
            "--multirun",
            "experiment=smoke",
            f"method={method}",
            "seed=0,1",
            f"train.test_after={str(test).lower()}",
            f"hydra.sweep.dir={tmp_path / name / 'sweep'}",
            *extra,
        ],
        cwd=REPO,
        env={**os.environ, "MLFLOW_TRACKING_URI": uri, "SDL_VIDEODRIVER": "dummy"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return MlflowClient(tracking_uri=uri), proc.stdout + proc.stderr


@pytest.mark.slow
def test_a_grouped_job_makes_the_runs_of_separate_jobs(tmp_path):
    apart, _ = _sweep(tmp_path, "apart")
    together, _ = _sweep(tmp_path, "together", "hydra.sweeper.seeds_per_job=2")
    assert len(list((tmp_path / "apart" / "sweep").glob("*/.lcbench_status.json"))) == 2
    assert len(list((tmp_path / "together" / "sweep").glob("*/.lcbench_status.json"))) == 1

    def runs(client):
        exp = client.get_experiment_by_name("lcbench")
        found = client.search_runs([exp.experiment_id], "tags.`lcbench.stage` != 'sweep'")
        return {r.data.tags["lcbench.seed"]: r for r in found}

    a, b = runs(apart), runs(together)
    assert sorted(a) == sorted(b) == ["0", "1"]
    for seed in ("0", "1"):
        assert a[seed].info.status == b[seed].info.status == "FINISHED"
        assert a[seed].data.tags["lcbench.config_hash"] == b[seed].data.tags["lcbench.config_hash"]
        assert b[seed].data.params["seeds"] == "[]"  # each run's config is its own seed's
        for key in ("train/return", "train/loss", "train/lane_changes"):
            ha = [(m.step, m.value) for m in apart.get_metric_history(a[seed].info.run_id, key)]
            hb = [(m.step, m.value) for m in together.get_metric_history(b[seed].info.run_id, key)]
            assert sorted(ha) == sorted(hb), (seed, key)
        assert b[seed].data.metrics["perf/agents"] == 2


@pytest.mark.slow
def test_a_pooled_job_makes_the_runs_of_separate_jobs(tmp_path):
    """DQN and rule-based DQN, two seeds each, as four jobs and as one pooled job of K = 4:
    the same runs (config hash, method, metric histories, test summaries); the pooled job's
    line says each method's tests apart."""
    apart, _ = _sweep(tmp_path, "apart", method="dqn,rule_dqn", test=True)
    pooled, said = _sweep(
        tmp_path,
        "pooled",
        "hydra.sweeper.seeds_per_job=0",
        "hydra.sweeper.pool=['method=dqn','method=rule_dqn']",
        method="dqn,rule_dqn",
        test=True,
    )
    assert len(list((tmp_path / "pooled" / "sweep").glob("*/.lcbench_status.json"))) == 1
    assert "dqn+rule_dqn reward=paper seeds=0,1: dqn " in said and "; rule_dqn " in said

    def runs(client, stage):
        exp = client.get_experiment_by_name("lcbench")
        found = client.search_runs([exp.experiment_id], f"tags.`lcbench.stage` = '{stage}'")
        return {(r.data.params["method.name"], r.data.tags["lcbench.seed"]): r for r in found}

    for stage in ("train", "test"):
        a, b = runs(apart, stage), runs(pooled, stage)
        assert sorted(a) == sorted(b) == [(m, s) for m in ("dqn", "rule_dqn") for s in "01"]
        for key, run in a.items():
            other = b[key]
            assert run.data.tags["lcbench.config_hash"] == other.data.tags["lcbench.config_hash"]
            assert other.data.params["pool"] == "[]"
            if stage == "test":  # the test summaries (its cost aside)
                assert _results(run) == _results(other) and _results(run)
                continue
            assert other.data.metrics["perf/agents"] == 4
            for metric in ("train/return", "train/loss", "train/lane_changes"):
                ha = [(m.step, m.value) for m in apart.get_metric_history(run.info.run_id, metric)]
                hb = [
                    (m.step, m.value) for m in pooled.get_metric_history(other.info.run_id, metric)
                ]
                assert sorted(ha) == sorted(hb), (key, metric)


def _results(run) -> dict:
    return {k: v for k, v in run.data.metrics.items() if not k.startswith("perf/")}


def _planned(tmp_path, *overrides: str) -> dict:
    """The jobs lcbench's sweeper plans for `overrides` (as `--multirun` sweeps them, the
    experiment's own sweep params included), in the order it launches them, and its plan
    file; the sweeper is Hydra's own instance of it, and nothing is launched."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.plugins import Plugins
    from hydra.types import HydraContext, RunMode

    from hydra_plugins.lcbench_sweeper.grouped_sweeper import PLAN_FILE
    from pipelines._common import CONF_DIR

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            loader = GlobalHydra.instance().config_loader()
            master = loader.load_configuration(
                "config", [*overrides, f"hydra.sweep.dir={tmp_path}"], RunMode.MULTIRUN
            )
            sweeper = Plugins.instance().instantiate_sweeper(
                config=master,
                hydra_context=HydraContext(config_loader=loader, callbacks=None),
                task_function=None,
            )
            params = [f"{k}={v}" for k, v in (sweeper.params or {}).items()]
            params += [o for o in overrides if not o.startswith(("experiment=", "hydra."))]
            parsed = OverridesParser.create(config_loader=loader).parse_overrides(params)
            (jobs,) = sweeper.split_arguments(parsed, None)
    finally:
        GlobalHydra.instance().clear()
    plan = json.loads((tmp_path / PLAN_FILE).read_text())
    assert plan["jobs"] == jobs
    return plan


def _method(job: list[str]) -> str:
    return next(o.partition("=")[2] for o in job if o.startswith("method="))


def test_a_sweep_starts_its_longest_jobs_first(tmp_path):
    """The paper table's order puts rules_only first; its two learning jobs now start first,
    and the three baselines fill the cores after them (each job's expected CPU, descending)."""
    plan = _planned(tmp_path / "table", "experiment=paper_table", "hydra.sweeper.seeds_per_job=5")
    assert [_method(job) for job in plan["jobs"]] == [
        "dqn",
        "rule_dqn",
        "rules_only",
        "keep_lane",
        "mobil",
    ]
    costs = plan["expected_cpu_s"]
    assert costs == sorted(costs, reverse=True) and costs[0] == costs[1] > 20 * costs[2]
    # one_at_a_time lists the published code's network last: its jobs are the dearest
    plan = _planned(
        tmp_path / "one",
        "experiment=one_at_a_time",
        "hydra.sweeper.seeds_per_job=0",
        "hydra.sweeper.pool=['method=dqn','method=rule_dqn']",
    )
    worlds = [next(o for o in job if o.startswith("world=")) for job in plan["jobs"]]
    assert worlds[:2] == ["world=keras_network", "world=code_updates"]
    assert len(worlds) == 10 and all("pool=['method=rule_dqn']" in job for job in plan["jobs"])


def test_a_sweep_with_a_point_that_does_not_validate_keeps_its_order(tmp_path):
    plan = _planned(tmp_path, "method=keep_lane,dqn", "agent.lr=0.00025,0")
    assert [j[:2] for j in plan["jobs"]] == [
        ["method=keep_lane", "agent.lr=0.00025"],
        ["method=keep_lane", "agent.lr=0"],
        ["method=dqn", "agent.lr=0.00025"],
        ["method=dqn", "agent.lr=0"],
    ]
    assert "expected_cpu_s" not in plan


def _learner(network="paper", updates=1, update_batch=None, core="fast", **job) -> Config:
    agent = AgentConfig(network=network, updates_per_decision=updates, update_batch=update_batch)
    return Config(env=EnvConfig(traffic_core=core), agent=agent, **job)


def test_the_cost_model_ranks_the_committed_runs_as_they_ran():
    """lcbench.cost against the committed train runs' CPU per agent-decision (results/runs,
    float32), by learner and traffic core: the same order, and each within 2x."""
    measured: dict[tuple, list[float]] = {}
    for path in sorted((REPO / "results" / "runs").glob("*-train.json.gz")):
        record = read_archive(path)
        params, metrics = record["params"], record["metrics"]
        if params.get("agent.precision", "float32") != "float32" or "perf/decisions" not in metrics:
            continue
        batch = params["agent.update_batch"]
        key = (
            params["agent.network"],
            int(params["agent.updates_per_decision"]),
            None if batch == "None" else int(batch),
            params["env.traffic_core"],
        )
        cpu, decisions = metrics["perf/cpu_seconds"][-1][1], metrics["perf/decisions"][-1][1]
        measured.setdefault(key, []).append(1e3 * cpu / decisions)
    assert len(measured) >= 5, sorted(measured)  # paper, SUMO, code updates, Keras, code learner
    medians = {key: statistics.median(ms) for key, ms in measured.items()}
    model = {
        key: cost.decision_ms(_learner(*key)) + cost.update_ms(_learner(*key)) for key in medians
    }
    assert sorted(medians, key=medians.get) == sorted(model, key=model.get), (medians, model)
    for key in medians:
        assert 0.5 < medians[key] / model[key] < 2.0, (key, medians[key], model[key])


def test_a_jobs_cost_counts_its_agents_laps_and_tests():
    one = cost.expected_cpu_s(_learner())
    assert cost.expected_cpu_s(_learner(seeds=[0, 1, 2])) == pytest.approx(3 * one)
    assert cost.expected_cpu_s(_learner(seeds=[0, 1], pool=["method=rule_dqn"])) == (
        pytest.approx(4 * one)
    )
    baseline = cost.expected_cpu_s(_learner(method=MethodConfig("keep_lane")))
    assert baseline * 50 < one  # 10 test laps against 100 laps of training and 10 of tests
    assert cost.expected_cpu_s(_learner(train=TrainConfig(episodes=200))) > 1.9 * one
    untested = cost.expected_cpu_s(_learner(train=TrainConfig(test_after=False)))
    assert untested == pytest.approx(one - baseline)
    assert cost.expected_cpu_s(_learner(network="keras_as_run")) > 5 * one
    assert cost.expected_cpu_s(_learner(core="sumo")) > one
    for core in TRAFFIC_CORES:  # every core and network has its constants
        assert cost.decision_ms(_learner(core=core)) > 0
    for network in NETWORKS:
        assert cost.update_ms(_learner(network=network)) > 0
