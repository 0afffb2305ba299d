"""The Hydra launchers of conf/hydra/launcher/: joblib by default, submitit_slurm's partition,
time and CPUs per task reaching the sbatch script (no SLURM here), and a submitit_local sweep
with one invalid point. (joblib sweeps run in test_scale_concurrency and test_scale_server.)"""

from __future__ import annotations

import json
import os
import stat

import joblib
import pytest
import submitit
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from mlflow.tracking import MlflowClient

from pipelines._common import CONF_DIR, STATUS_FILE

pytestmark = pytest.mark.filterwarnings("ignore:(?s).*is validated against ConfigStore schema")


def _hydra_cfg(*overrides: str):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def test_multirun_launches_with_joblib_one_job_per_core_by_default():
    launcher = _hydra_cfg().hydra.launcher
    assert launcher._target_.endswith("JoblibLauncher")
    assert launcher.n_jobs == -1
    assert joblib.effective_n_jobs(launcher.n_jobs) == joblib.cpu_count()  # -1: one per core
    assert launcher.prefer == "processes"


def test_submitit_slurm_takes_partition_time_and_cpus_into_the_sbatch_script(tmp_path, monkeypatch):
    cfg = _hydra_cfg(
        "hydra/launcher=submitit_slurm",
        "hydra.launcher.partition=cpu",
        "hydra.launcher.timeout_min=45",
        "hydra.launcher.cpus_per_task=4",
        "hydra.launcher.mem_gb=8",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        "hydra.job.name=train",
    )
    assert cfg.hydra.launcher._target_.endswith("SlurmLauncher")
    # No SLURM here: an `srun` on PATH satisfies submitit's check, and an `sbatch` on PATH
    # keeps the script it is handed and answers as SLURM does. Everything up to that call is the
    # plugin's and submitit's own; only waiting for the jobs' results is cut short.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    submitted = tmp_path / "submitted.sh"
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")
    (bin_dir / "sbatch").write_text(
        f'#!/bin/sh\ncp "$1" "{submitted}"\necho "Submitted batch job 4242"\n'
    )
    for tool in ("srun", "sbatch"):
        (bin_dir / tool).chmod(stat.S_IRWXU)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")

    class NoSlurmHere(Exception):
        pass

    def results(job):
        raise NoSlurmHere(job.job_id)

    monkeypatch.setattr(submitit.SlurmJob, "results", results)
    launcher = instantiate(cfg.hydra.launcher)
    launcher.setup(hydra_context=None, task_function=None, config=cfg)
    with pytest.raises(NoSlurmHere, match="^4242_0$"):  # the first array task's id, from sbatch
        launcher.launch([["method=dqn", "seed=0"], ["method=dqn", "seed=1"]], 0)

    script = submitted.read_text().splitlines()
    folder = tmp_path / "sweep" / ".submitit" / "%j"  # conf: ${hydra.sweep.dir}/.submitit/%j
    for line in (
        "#SBATCH --partition=cpu",
        "#SBATCH --time=45",
        "#SBATCH --cpus-per-task=4",
        "#SBATCH --mem=8GB",
        "#SBATCH --job-name=train",
        "#SBATCH --array=0-1%2",  # both points in one array job
    ):
        assert line in script, line
    assert any(line.endswith("-m submitit.core._submit " + str(folder)) for line in script)
    # each array task runs the launcher on its own point of the sweep
    points = {}
    for task in (0, 1):
        pickled = folder.parent / f"4242_{task}" / f"4242_{task}_submitted.pkl"
        delayed = submitit.helpers.DelayedSubmission.load(pickled)
        overrides, _, num, _ = delayed.args[:4]
        points[num] = overrides
    assert points == {0: ["method=dqn", "seed=0"], 1: ["method=dqn", "seed=1"]}


@pytest.mark.slow
def test_submitit_local_sweep_with_one_invalid_point(run_pipeline, tmp_path):
    """One sweep for two items (a process per point is dear here): submitit_local end to end
    into MLflow, and a bad point that fails alone, in its own log and in the summary."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sweep = tmp_path / "sweep"
    proc = run_pipeline(
        "pipelines.train",
        "--multirun",
        "hydra/launcher=submitit_local",
        "method=keep_lane",
        "env=smoke",
        "test.episodes=2",
        "progress=false",
        "agent.lr=0.00025,0",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={sweep}",
    )
    assert proc.returncode == 1, proc.stderr[-3000:]  # a sweep with a failed point exits 1
    assert list((sweep / ".submitit").iterdir())  # the jobs went through submitit
    summary = proc.stderr[proc.stderr.index("lcbench-train: sweep") :].splitlines()
    assert summary[0].endswith(": 1 of 2 points failed"), summary
    assert summary[1].startswith("  failed #1 agent.lr=0,")
    assert "bad input: agent.lr=0.0: must be in (0, 1]" in summary[1]

    status = {}
    for path in sweep.rglob(STATUS_FILE):
        record = json.loads(path.read_text())
        status[record["num"]] = record
    assert status[0]["status"] == "COMPLETED" and status[1]["status"] == "FAILED"
    assert f"(log: {status[1]['log']})" in summary[1]
    bad_log = open(status[1]["log"]).read()  # the point's own log says why
    assert "bad input: agent.lr=0.0: must be in (0, 1]" in bad_log
    assert "must be in (0, 1]" not in open(status[0]["log"]).read()

    client = MlflowClient(tracking_uri=uri)
    exp_id = client.get_experiment_by_name("lcbench").experiment_id
    (run,) = client.search_runs([exp_id], "tags.`lcbench.stage` != 'sweep'")
    assert run.info.status == "FINISHED" and run.data.params["agent.lr"] == "0.00025"
    assert run.data.tags["lcbench.method"] == "keep_lane"
    # the sweep's parent run: the point's run is its child; it failed, with one point failed
    (sweep,) = client.search_runs([exp_id], "tags.`lcbench.stage` = 'sweep'")
    assert run.data.tags["mlflow.parentRunId"] == sweep.info.run_id
    assert sweep.info.status == "FAILED" and sweep.data.metrics["sweep/failed"] == 1
    assert sweep.data.metrics["sweep/finished"] == 1
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "test/avg_speed_mph")]
    assert steps == [0, 1] and "test/safety_rate" in run.data.metrics


@pytest.mark.slow
def test_evaluate_sweep_summarizes_its_points_too(run_pipeline, tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = run_pipeline(
        "pipelines.evaluate",
        "--multirun",
        "method=keep_lane",
        "env=smoke",
        "test.episodes=1",
        "progress=false",
        "agent.lr=0,0.00025",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    )
    assert proc.returncode == 1, proc.stderr[-3000:]
    summary = proc.stderr[proc.stderr.index("lcbench-evaluate: sweep") :].splitlines()
    assert summary[0].endswith(": 1 of 2 points failed"), summary
    assert summary[1].startswith("  failed #0 agent.lr=0,")
    assert "bad input: agent.lr=0.0: must be in (0, 1]" in summary[1]
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.get_experiment_by_name("lcbench").experiment_id
    (run,) = client.search_runs([exp_id], "tags.`lcbench.stage` != 'sweep'")
    assert run.info.status == "FINISHED" and run.data.params["agent.lr"] == "0.00025"
    (sweep,) = client.search_runs([exp_id], "tags.`lcbench.stage` = 'sweep'")
    assert sweep.data.tags["lcbench.sweep_entry"] == "evaluate"
