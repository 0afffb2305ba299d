"""The hyperparameter search's side of MLflow: where its Optuna study lives, the objective of a
trial read back from the trial's test runs, and the tags that tie those runs to the trial.

A trial is one job of the train pipeline (its validation seeds trained together, each its own
run, then tested); the sweeper (`hydra_plugins.lcbench_optuna`) asks Optuna for the trial's
values and tells it what this module reads. The objective is read from MLflow, not from the
job's return value alone, so a trial whose runs were already FINISHED (skipped) scores the
same as the trial that made them.
"""

from __future__ import annotations

from pathlib import Path

from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.names import STUDY_TAG, TRIAL_TAG
from lcbench.tracking.store import sqlite_path

STORAGE_FILE = "optuna.db"


def storage_next_to(tracking_uri: str) -> str | None:
    """`sqlite:///<dir>/optuna.db` beside an SQLite MLflow store at `sqlite:///<dir>/<file>`,
    so that the study is kept (and resumed) with the runs; None for any other store."""
    path = sqlite_path(tracking_uri)
    if path is None:
        return None
    return f"sqlite:///{Path(path).with_name(STORAGE_FILE)}"


def trial_runs(result: dict) -> list[dict]:
    """(seed, train run id, test run id) of each run of a train-pipeline job's result."""
    runs = []
    for entry in result.get("runs", []):
        test = entry.get("test") or {}
        runs.append(
            {
                "seed": entry["seed"],
                "train_run_id": entry["train"]["run_id"],
                "test_run_id": test.get("run_id"),
            }
        )
    return runs


def trial_objective(client: MlflowClient, result: dict, metric: str) -> tuple[float, list[dict]]:
    """The mean over the trial's validation seeds of `metric` (a test run's summary, e.g.
    test/mean_return), with each seed's run ids and value. ValueError when a seed has no test
    run or its run lacks the metric (e.g. train.test_after=false)."""
    runs = trial_runs(result)
    if not runs:
        raise ValueError("the trial made no runs")
    for run in runs:
        if run["test_run_id"] is None:
            raise ValueError(f"seed {run['seed']} has no test run to score (train.test_after?)")
        metrics = tracking.retry(client.get_run, run["test_run_id"]).data.metrics
        if metric not in metrics:
            raise ValueError(f"test run {run['test_run_id']} has no metric {metric!r}")
        run["value"] = float(metrics[metric])
    return sum(r["value"] for r in runs) / len(runs), runs


def tag_trial(client: MlflowClient, runs: list[dict], study: str, trial: int) -> None:
    """Tag the trial's train and test runs with the study and the trial number (of the latest
    trial that used them: a finished run suggested again is reused, not run again)."""
    for run in runs:
        for run_id in (run["train_run_id"], run["test_run_id"]):
            if run_id is not None:
                tracking.retry(client.set_tag, run_id, STUDY_TAG, study)
                tracking.retry(client.set_tag, run_id, TRIAL_TAG, str(trial))
