"""The greedy policy of a train run as an MLflow Model (pyfunc): logged, found and loaded.

The model is pyfunc's `loader_module` workflow: its MLmodel names this module and its only data
is the Q-network's state dict. Loading it (`mlflow.pyfunc.load_model("runs:/<id>/policy")`,
`mlflow models serve --env-manager local`) imports the installed lcbench and reads the weights
with `torch.load(weights_only=True)`, so no pickled object and no code copied into the artifact
store runs; lcbench must be installed where it is loaded. Input: a batch of the paper's
observations, `grid` (B, 45, 3) and `ego` (B, 3) float32; output: the greedy actions (B,),
0 keep, 1 right, 2 left.

It is logged through lcbench's client rather than `mlflow.pyfunc.log_model`, which would use the
process-wide tracking URI and experiment instead of the run's.
"""

from __future__ import annotations

import tempfile
from importlib import metadata
from pathlib import Path

import mlflow
import numpy as np
import torch
from mlflow.entities import LoggedModel, LoggedModelOutput, LoggedModelStatus
from mlflow.models import Model, ModelSignature
from mlflow.pyfunc import PyFuncModel
from mlflow.tracking import MlflowClient
from mlflow.types import Schema, TensorSpec

from lcbench import tracking
from lcbench.agents.network import GRID_SHAPE, network_of
from lcbench.agents.policies import greedy_actions
from lcbench.env.observation import encode
from lcbench.names import POLICY_MODEL, TAG_PREFIX
from lcbench.tracking.identity import PACKAGES

LOADER_MODULE = __name__
WEIGHTS_FILE = "q_network.pt"  # the model's data: the QValueActor's state dict
SIGNATURE = ModelSignature(
    inputs=Schema(
        [
            TensorSpec(np.dtype(np.float32), (-1, *GRID_SHAPE), "grid"),
            TensorSpec(np.dtype(np.float32), (-1, 3), "ego"),
        ]
    ),
    outputs=Schema([TensorSpec(np.dtype(np.int64), (-1,), "action")]),
)


class GreedyPolicyModel:
    """What MLflow's pyfunc wraps: `predict({"grid": (B, 45, 3), "ego": (B, 3)})` -> (B,)."""

    def __init__(self, q_network_state: dict) -> None:
        self.network = network_of(q_network_state)
        self.q_network_state = q_network_state
        self._act = greedy_actions(q_network_state)

    def get_raw_model(self) -> dict:
        """The Q-network's state dict (`PyFuncModel.get_raw_model()`): what the test stage
        stacks to drive several laps in one forward pass."""
        return self.q_network_state

    def predict(self, model_input: dict, params: dict | None = None) -> np.ndarray:
        grid = np.asarray(model_input["grid"], dtype=np.float32)
        ego = np.asarray(model_input["ego"], dtype=np.float32)
        return self._act(grid, ego)


def _load_pyfunc(data_path: str) -> GreedyPolicyModel:
    """pyfunc's entry point (the MLmodel's loader_module): the model from its weights file."""
    return GreedyPolicyModel(tracking.read_q_network(data_path, f"policy model {data_path}"))


def input_example() -> dict[str, np.ndarray]:
    """Two scenes encoded as the env encodes them: an open road in the middle lane at 30 MPH,
    and the ego held up 14 m behind a 25 MPH car with a car beside it on the left."""
    scenes = [
        encode(0.0, 1, 30.0, np.array([]), np.array([], int), np.array([])),
        encode(0.0, 1, 30.0, np.array([14.0, -3.0]), np.array([1, 0]), np.array([25.0, 31.0])),
    ]
    return {key: np.stack([scene[key] for scene in scenes]) for key in ("grid", "ego")}


def _requirements() -> list[str]:
    """What the model runs on, pinned to this process's versions (lcbench itself is not on an
    index: load the model where lcbench is installed)."""
    out = []
    for package in PACKAGES:
        if package == "lcbench":
            continue
        try:
            out.append(f"{package}=={metadata.version(package)}")
        except metadata.PackageNotFoundError:
            continue
    return out


def _policy_models(client: MlflowClient, run) -> list[LoggedModel]:
    """The run's logged models named POLICY_MODEL, newest first."""
    found = tracking.retry(
        client.search_logged_models,
        [run.info.experiment_id],
        filter_string=f"name = '{POLICY_MODEL}' AND source_run_id = '{run.info.run_id}'",
        order_by=[{"field_name": "creation_time", "ascending": False}],
    )
    return list(found)


def find_policy_model(client: MlflowClient, run_id: str) -> LoggedModel | None:
    """The run's READY policy model, or None (a run trained before lcbench logged one)."""
    run = tracking.retry(client.get_run, run_id)
    ready = [m for m in _policy_models(client, run) if m.status == LoggedModelStatus.READY]
    return ready[0] if ready else None


def log_policy_model(
    client: MlflowClient, run_id: str, q_network_state: dict, step: int = 0
) -> LoggedModel:
    """Log the greedy policy of `q_network_state` as the run's MLflow Model POLICY_MODEL (with
    the run's config as its params and its lcbench tags), linked to the run at `step`.

    A policy model of the run that never became READY (its logging was killed) is deleted
    first, so that `runs:/<id>/policy` names one model."""
    run = tracking.retry(client.get_run, run_id)
    for stale in _policy_models(client, run):
        if stale.status != LoggedModelStatus.READY:
            tracking.retry(client.delete_logged_model, stale.model_id)
    tags = {k: v for k, v in run.data.tags.items() if k.startswith(TAG_PREFIX)}
    model = tracking.retry(
        client.create_logged_model,
        run.info.experiment_id,
        name=POLICY_MODEL,
        source_run_id=run_id,
        params=dict(run.data.params),
        tags=tags,
        model_type="greedy-policy",
    )
    try:
        with tempfile.TemporaryDirectory() as tmp:
            weights = Path(tmp) / WEIGHTS_FILE
            torch.save(q_network_state, weights)
            local = Path(tmp) / POLICY_MODEL
            mlflow.pyfunc.save_model(
                str(local),
                loader_module=LOADER_MODULE,
                data_path=str(weights),
                signature=SIGNATURE,
                input_example=input_example(),
                pip_requirements=_requirements(),
                metadata={
                    "network": network_of(q_network_state),
                    "actions": "0 keep, 1 right, 2 left",
                },
                mlflow_model=Model(
                    artifact_path=model.artifact_location,
                    model_uuid=model.model_id,
                    run_id=run_id,
                    model_id=model.model_id,
                ),
            )
            tracking.retry(client.log_model_artifacts, model.model_id, str(local))
        tracking.retry(client.log_outputs, run_id, [LoggedModelOutput(model.model_id, step)])
    except BaseException:
        try:
            client.finalize_logged_model(model.model_id, LoggedModelStatus.FAILED)
        except Exception:
            pass  # the error that stopped the logging matters more
        raise
    return tracking.retry(client.finalize_logged_model, model.model_id, LoggedModelStatus.READY)


def load_policy_model(client: MlflowClient, run_id: str) -> PyFuncModel | None:
    """The run's policy as MLflow's pyfunc loads it, or None when the run has none. A model
    whose MLmodel names another loader or carries code is refused (it would run that code)."""
    found = find_policy_model(client, run_id)
    if found is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        local = tracking.retry(
            mlflow.artifacts.download_artifacts,
            artifact_uri=found.artifact_location,
            dst_path=tmp,
            tracking_uri=client.tracking_uri,
        )
        conf = Model.load(str(Path(local) / "MLmodel")).flavors.get("python_function", {})
        if conf.get("loader_module") != LOADER_MODULE or conf.get("code"):
            raise tracking.TrackingError(
                f"run {run_id}: its MLflow Model {POLICY_MODEL} ({found.model_id}) is not"
                f" lcbench's greedy policy (loader_module {conf.get('loader_module')!r}, code"
                f" {conf.get('code')!r}); refusing to run code from an artifact"
            )
        return mlflow.pyfunc.load_model(local)
