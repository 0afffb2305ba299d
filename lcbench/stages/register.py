"""A chosen train run's policy in MLflow's model registry, with the metrics of its test run.

Everything is checked before anything is written: the run is a FINISHED train run and has a
FINISHED test run (the newest one in the traffic it trained in gives the metrics, never a
transfer test in another traffic core, `test.traffic_core`). A run trained before lcbench
logged its policy as an MLflow Model gets that model first, from its `model/q_network.pt`. A
run already registered under the name is not registered again.
"""

from __future__ import annotations

from dataclasses import dataclass

from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import RESOURCE_ALREADY_EXISTS, ErrorCode
from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.errors import first_line
from lcbench.names import (
    MEAN_LANE_CHANGES,
    MEAN_SPEED,
    REGISTERED_MODEL,
    SAFETY_RATE,
    TAGS,
    TEST_RUN_ID_TAG,
    TEST_SUMMARIES,
)
from lcbench.stages.policy_model import find_policy_model, log_policy_model
from lcbench.tracking.lease import tag_filter


@dataclass
class Registration:
    version: ModelVersion
    model_id: str  # the run's logged model the version is made from
    new: bool  # False: the run was registered under this name already
    logged_model: bool  # True: the run had no MLflow Model; it was logged from its state dict


def _train_run(client: MlflowClient, run_id: str):
    try:
        run = tracking.retry(client.get_run, run_id)
    except MlflowException as exc:
        raise tracking.TrackingError(
            f"run_id={run_id}: no such run in {client.tracking_uri} ({first_line(exc)})"
        ) from None
    stage = run.data.tags.get(TAGS["stage"])
    if stage != "train" or run.info.status != "FINISHED":
        raise tracking.TrackingError(
            f"run_id={run_id}: not a FINISHED train run (stage {stage}, status"
            f" {run.info.status}); register the train run of a trained method"
        )
    return run


def _test_run(client: MlflowClient, run):
    """The newest FINISHED test run of the train run in the traffic core it trained in."""
    query = tag_filter({TAGS["stage"]: "test", TAGS["train_run_id"]: run.info.run_id})
    found = tracking.search_all(
        client, [run.info.experiment_id], f"{query} and attributes.status = 'FINISHED'"
    )
    tests = sorted(
        (t for t in found if TAGS["test_core"] not in t.data.tags),
        key=lambda t: t.info.start_time,
        reverse=True,
    )
    if not tests:
        raise tracking.TrackingError(
            f"run_id={run.info.run_id}: has no FINISHED test run to take the metrics from; run"
            f" pipelines.evaluate test.train_run_id={run.info.run_id} first"
        )
    return tests[0]


def _describe(run, test) -> tuple[dict[str, str], str]:
    """The version's tags (the run's identity, the test summaries, both run ids) and a one-line
    description of what the policy did in its test laps."""
    tags = {tag: run.data.tags[tag] for tag in TAGS.values() if tag in run.data.tags}
    metrics = {k: test.data.metrics[k] for k in TEST_SUMMARIES if k in test.data.metrics}
    tags.update({k: f"{v:g}" for k, v in metrics.items()})
    tags[TAGS["train_run_id"]] = run.info.run_id
    tags[TEST_RUN_ID_TAG] = test.info.run_id
    t = run.data.tags
    who = " ".join(f"{key}={t[TAGS[key]]}" for key in ("reward", "rules", "seed") if TAGS[key] in t)
    nan = float("nan")
    description = (
        f"{t.get(TAGS['method'], '?')} {who} (train run {run.info.run_id}):"
        f" {metrics.get(MEAN_SPEED, nan):.1f} MPH,"
        f" {metrics.get(MEAN_LANE_CHANGES, nan):.2f} lane changes per episode, safety rate"
        f" {metrics.get(SAFETY_RATE, nan):.2f} over {test.data.params.get('test.episodes', '?')}"
        f" test episodes (test run {test.info.run_id})"
    )
    return tags, description


def register_policy(
    client: MlflowClient, run_id: str, name: str = REGISTERED_MODEL
) -> Registration:
    """Register the train run's policy model as a new version of `name` (created if need be),
    tagged with the run's identity and its test metrics; TrackingError (one line) if the run
    cannot be registered."""
    run = _train_run(client, run_id)
    test = _test_run(client, run)
    tags, description = _describe(run, test)
    run_id = run.info.run_id
    model = find_policy_model(client, run_id)
    done = tracking.retry(client.search_model_versions, f"name = '{name}' and run_id = '{run_id}'")
    if done and model is not None:
        return Registration(max(done, key=lambda v: int(v.version)), model.model_id, False, False)
    logged = model is None
    if logged:
        episodes = int(run.data.params.get("train.episodes", 1))
        state = tracking.load_q_network(client, run_id)
        model = log_policy_model(client, run_id, state, step=episodes - 1)
    try:
        tracking.retry(client.create_registered_model, name)
    except MlflowException as exc:
        if exc.error_code != ErrorCode.Name(RESOURCE_ALREADY_EXISTS):
            raise
    # the model's own location, not `models:/<model id>`: an SQLite registry resolves that
    # through MLflow's process-wide tracking URI, not this client's store
    version = tracking.retry(
        client.create_model_version,
        name,
        model.artifact_location,
        run_id=run_id,
        tags=tags,
        description=description,
        model_id=model.model_id,
    )
    return Registration(version, model.model_id, True, logged)
