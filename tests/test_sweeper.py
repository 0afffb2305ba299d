"""lcbench's sweeper: the basic sweeper with the seeds of a configuration grouped into jobs, and
the grouping changes nothing a run computes."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import REPO
from mlflow.tracking import MlflowClient

from hydra_plugins.lcbench_sweeper.grouped_sweeper import group_seeds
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
