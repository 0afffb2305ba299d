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
from pipelines.reproduce import seeds_per_job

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


def test_reproduce_keeps_every_core_busy():
    # paper_table: 2 learning methods x 5 seeds; on 2 cores, one job per method with all seeds
    assert seeds_per_job("paper_table", 2) == 5
    assert seeds_per_job("paper_table", 4) == 3  # 10 runs over 4 cores: 4 jobs of <= 3 seeds
    assert seeds_per_job("reward_ablation", 2) == 3  # 12 configurations: all 3 seeds each
    assert seeds_per_job("precision", 2) == 5  # bfloat16's two methods: one job of 5 each


def _sweep(tmp_path, name: str, *extra: str) -> MlflowClient:
    uri = f"sqlite:///{tmp_path / name / 'mlflow.db'}"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipelines.train",
            "--multirun",
            "experiment=smoke",
            "method=dqn",
            "seed=0,1",
            "train.test_after=false",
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
    return MlflowClient(tracking_uri=uri)


@pytest.mark.slow
def test_a_grouped_job_makes_the_runs_of_separate_jobs(tmp_path):
    apart = _sweep(tmp_path, "apart")
    together = _sweep(tmp_path, "together", "hydra.sweeper.seeds_per_job=2")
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
