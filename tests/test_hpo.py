"""The hyperparameter search (experiment=hpo_dqn): its search space and validation seeds as the
config composes them, the objective read back from a real MLflow store, the study kept beside
the store, and, end to end at smoke scale, a study that resumes where it stopped."""

from __future__ import annotations

import os
import subprocess
import sys

import optuna
import pytest
from conftest import REPO
from mlflow.tracking import MlflowClient
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

from hydra_plugins.lcbench_optuna.optuna_sweeper import grid_points, parse
from lcbench import hpo
from lcbench.names import STUDY_TAG, TRIAL_TAG
from pipelines._common import compose_config


def test_the_study_is_kept_beside_an_sqlite_store():
    assert hpo.storage_next_to("sqlite:////data/runs/mlflow.db") == "sqlite:////data/runs/optuna.db"
    assert hpo.storage_next_to("sqlite:///mlflow.db") == "sqlite:///optuna.db"
    assert hpo.storage_next_to("http://127.0.0.1:5000") is None


def test_the_search_space_and_the_validation_seeds():
    cfg = compose_config("config", ["experiment=hpo_dqn"], hydra=True)
    sweeper = cfg.hydra.sweeper
    assert sweeper._target_.endswith("lcbench_optuna.optuna_sweeper.OptunaSweeper")
    space, fixed = parse([f"{k}={v}" for k, v in sweeper.params.items()])
    assert space == {
        "agent.lr": FloatDistribution(1e-5, 3e-3, log=True),
        "agent.gamma": FloatDistribution(0.8, 0.99),
        "agent.target_update_every": IntDistribution(1, 500, log=True),
        "agent.batch_size": CategoricalDistribution([16, 32, 64]),
    }
    assert fixed == {}
    assert grid_points({"method": sweeper.grid.method.split(",")}) == [
        {"method": "dqn"},
        {"method": "rule_dqn"},
    ]
    # the trials' seeds are never the paper table's (0-4), so neither are their laps
    paper = compose_config("config", ["experiment=paper_table"], hydra=True)
    paper_seeds = {int(s) for s in str(paper.hydra.sweeper.params.seed).split(",")}
    assert list(cfg.seeds) == [100, 101] and cfg.seed == 100
    assert not paper_seeds & set(cfg.seeds)
    # the other experiments keep lcbench's grouping sweeper
    assert paper.hydra.sweeper._target_.endswith("grouped_sweeper.GroupedSweeper")


def test_parse_keeps_fixed_values_and_refuses_a_range():
    space, fixed = parse(["agent.gamma=0.9", "seeds=[100,101]", "agent.lr=choice(0.1,0.2)"])
    assert fixed == {"agent.gamma": "0.9", "seeds": "[100,101]"}
    assert space == {"agent.lr": CategoricalDistribution([0.1, 0.2])}
    with pytest.raises(ValueError, match="choice"):
        parse(["agent.batch_size=range(16,64,16)"])


def _run(client, exp, seed, metrics):
    rid = client.create_run(exp, tags={"lcbench.seed": str(seed)}).info.run_id
    for key, value in metrics.items():
        client.log_metric(rid, key, value)
    client.set_terminated(rid)
    return rid


def test_the_objective_is_the_mean_over_the_trials_test_runs(tmp_path):
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("lcbench", artifact_location=(tmp_path / "art").as_uri())
    runs = []
    for seed, value in ((100, -3.0), (101, 5.0)):
        train = _run(client, exp, seed, {})
        test = _run(client, exp, seed, {"test/mean_return": value, "test/safety_rate": 0.5})
        # as the train pipeline returns them; a skipped (reused) run has no summary in it
        runs.append({"seed": seed, "train": {"run_id": train}, "test": {"run_id": test}})
    result = {"tracking_uri": "x", "runs": runs}
    value, per_seed = hpo.trial_objective(client, result, "test/mean_return")
    assert value == 1.0 and [r["value"] for r in per_seed] == [-3.0, 5.0]
    assert hpo.trial_objective(client, result, "test/safety_rate")[0] == 0.5
    hpo.tag_trial(client, per_seed, "hpo_dqn-dqn", 7)
    for r in per_seed:
        for rid in (r["train_run_id"], r["test_run_id"]):
            tags = client.get_run(rid).data.tags
            assert tags[STUDY_TAG] == "hpo_dqn-dqn" and tags[TRIAL_TAG] == "7"
    with pytest.raises(ValueError, match="no metric 'test/nope'"):
        hpo.trial_objective(client, result, "test/nope")
    untested = {"runs": [{"seed": 100, "train": {"run_id": runs[0]["train"]["run_id"]}}]}
    with pytest.raises(ValueError, match="seed 100 has no test run"):
        hpo.trial_objective(client, untested, "test/mean_return")


def _sweep(tmp_path, *extra):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipelines.train",
            "--multirun",
            "experiment=smoke_hpo_dqn",
            f"hydra.sweep.dir={tmp_path / 'sweep'}",
            *extra,
        ],
        cwd=REPO,
        env={**os.environ, "MLFLOW_TRACKING_URI": uri, "SDL_VIDEODRIVER": "dummy"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return MlflowClient(tracking_uri=uri), proc


def _runs(client, stage: str = "!= 'sweep'"):
    """The trials' runs (by default), or with `stage="= 'sweep'"` the sweep's parent run."""
    exps = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(exps, f"tags.`lcbench.stage` {stage}", max_results=1000)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_smoke_search_scores_its_trials_from_mlflow_and_resumes(tmp_path):
    client, _ = _sweep(tmp_path)
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"  # beside the MLflow store
    names = sorted(s.study_name for s in optuna.get_all_study_summaries(storage))
    assert names == ["smoke_hpo_dqn-dqn", "smoke_hpo_dqn-rule_dqn"]
    runs = {r.info.run_id: r for r in _runs(client)}
    assert len(runs) == 2 * 2 * 2  # 2 studies x 2 trials x (train, test) of seed 100
    (parent,) = _runs(client, "= 'sweep'")  # the search's parent run: every trial's runs under it
    assert {r.data.tags["mlflow.parentRunId"] for r in runs.values()} == {parent.info.run_id}
    for name, method in zip(names, ("dqn", "rule_dqn"), strict=True):
        study = optuna.load_study(study_name=name, storage=storage)
        trials = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
        assert len(trials) == 2
        for trial in trials:
            (seed_run,) = trial.user_attrs["runs"]
            test = runs[seed_run["test_run_id"]]
            train = runs[seed_run["train_run_id"]]
            assert trial.value == test.data.metrics["test/mean_return"]
            for run in (train, test):
                tags = run.data.tags
                assert tags[STUDY_TAG] == name and tags[TRIAL_TAG] == str(trial.number)
                assert tags["lcbench.method"] == method and tags["lcbench.seed"] == "100"
                assert tags["lcbench.experiment"] == "smoke_hpo_dqn"
                assert float(run.data.params["agent.lr"]) == trial.params["agent.lr"]
                assert run.data.params["agent.batch_size"] == str(trial.params["agent.batch_size"])
    assert (tmp_path / "sweep" / "optimization_results.yaml").exists()

    # the same command again: the studies have their trials, nothing runs
    client, proc = _sweep(tmp_path)
    assert len(_runs(client)) == len(runs)
    # a trial left RUNNING (a sweep killed mid-trial) comes again first, with its values
    study = optuna.load_study(study_name=names[0], storage=storage)
    stale = study.ask(
        {
            "agent.lr": FloatDistribution(1e-5, 3e-3, log=True),
            "agent.gamma": FloatDistribution(0.8, 0.99),
            "agent.target_update_every": IntDistribution(1, 500, log=True),
            "agent.batch_size": CategoricalDistribution([16, 32, 64]),
        }
    )
    # one more trial per study
    client, _ = _sweep(tmp_path, "hydra.sweeper.n_trials=3")
    assert len(_runs(client)) == len(runs) + 2 * 2
    assert [r.info.run_id for r in _runs(client, "= 'sweep'")] == [parent.info.run_id]
    for name in names:
        study = optuna.load_study(study_name=name, storage=storage)
        assert len(study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))) == 3
    study = optuna.load_study(study_name=names[0], storage=storage)
    assert study.trials[stale.number].state == optuna.trial.TrialState.FAIL
    assert study.trials[-1].params == stale.params
    assert study.trials[-1].state == optuna.trial.TrialState.COMPLETE
