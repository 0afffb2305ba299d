"""A method's policy for a test lap: a baseline, or the greedy policy of a train run in MLflow."""

from __future__ import annotations

from collections.abc import Callable

from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.agents.policies import BASELINES, Policy, greedy_policy
from lcbench.config import Config
from lcbench.names import LEARNING_METHODS

PolicyFactory = Callable[[object], Policy]  # env -> policy (the baselines read their env)


def load_greedy_policy(run_id: str, tracking_uri: str | None = None) -> Policy:
    """The greedy policy (obs dict -> action) of a finished train run, from MLflow."""
    client = tracking.connect(tracking.resolve_tracking_uri(tracking_uri))
    return greedy_policy(tracking.load_q_network(client, run_id))


def policy_factory(cfg: Config, client: MlflowClient, train_run_id: str | None) -> PolicyFactory:
    """`env -> policy` for the method; a learned one is loaded from its train run."""
    name = cfg.method.name
    if name not in LEARNING_METHODS:
        return BASELINES[name]
    if train_run_id is None:
        raise tracking.TrackingError(
            f"no finished train run for method={name} seed={cfg.seed} with this config;"
            " run pipelines.train first or set test.train_run_id"
        )
    policy = greedy_policy(tracking.load_q_network(client, train_run_id))
    return lambda env: policy
