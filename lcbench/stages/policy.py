"""A method's policy for a test lap: a baseline, or the greedy policy of a train run in MLflow.

A train run's policy is loaded the one way every stage uses: its MLflow Model (`runs:/<id>/policy`,
lcbench.stages.policy_model). `greedy_policy_of` acts through the model's predict (anatomy's
replays, `load_greedy_policy`); the test stage acts on the models' weights, the laps of all its
seeds in one forward pass (`LapsPolicies`), with each model's Q-values bit for bit (tested), so
a test lap acts as the served model answers.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.agents.policies import (
    BASELINES,
    GreedyLaps,
    LapsPolicy,
    Policy,
    each_lap,
    greedy_policy,
)
from lcbench.config import Config
from lcbench.names import LEARNING_METHODS, POLICY_MODEL, Q_NETWORK_ARTIFACT
from lcbench.stages.policy_model import load_policy_model

PolicyFactory = Callable[[object], Policy]  # env -> policy (the baselines read their env)
log = logging.getLogger(__name__)


def load_greedy_policy(run_id: str, tracking_uri: str | None = None) -> Policy:
    """The greedy policy (obs dict -> action) of a finished train run, from MLflow."""
    client = tracking.connect(tracking.resolve_tracking_uri(tracking_uri))
    return greedy_policy_of(client, run_id)


def _without_model(run_id: str) -> None:
    log.info(
        "train run %s has no MLflow Model %r (trained before lcbench logged one): using its %s",
        run_id,
        POLICY_MODEL,
        Q_NETWORK_ARTIFACT,
    )


def greedy_policy_of(client: MlflowClient, run_id: str) -> Policy:
    """The train run's MLflow Model on one observation. A run trained before lcbench logged the
    model has only its state dict: that is used instead, and said in one line."""
    model = load_policy_model(client, run_id)
    if model is None:
        _without_model(run_id)
        return greedy_policy(tracking.load_q_network(client, run_id))

    def act(obs: dict) -> int:
        return int(model.predict({"grid": obs["grid"][None], "ego": obs["ego"][None]})[0])

    return act


def policy_factory(cfg: Config, client: MlflowClient, train_run_id: str | None) -> PolicyFactory:
    """`env -> policy` for the method; a learned one is loaded from its train run."""
    return method_policy(cfg.method.name, cfg.seed, client, train_run_id)


def method_policy(
    name: str, seed: int, client: MlflowClient, train_run_id: str | None
) -> PolicyFactory:
    """`policy_factory` by the method's name (and the seed its refusal names)."""
    if name not in LEARNING_METHODS:
        return BASELINES[name]
    _require(train_run_id, name, seed)
    policy = greedy_policy_of(client, train_run_id)
    return lambda env: policy


def _require(train_run_id: str | None, name: str, seed: int) -> None:
    if train_run_id is None:
        raise tracking.TrackingError(
            f"no finished train run for method={name} seed={seed} with this config;"
            " run pipelines.train first or set test.train_run_id"
        )


def q_network_state_of(client: MlflowClient, run_id: str) -> dict:
    """The Q-network state dict of the train run's MLflow Model (as its loader reads it), or of
    its checkpointed network when it has no model (said in one line)."""
    model = load_policy_model(client, run_id)
    if model is None:
        _without_model(run_id)
        return tracking.load_q_network(client, run_id)
    return model.get_raw_model()


class LapsPolicies:
    """The policies of test laps of the agents of one job (one method, or learning ones only),
    loaded up front (a missing train run or model fails before any test run starts)."""

    def __init__(
        self, cfgs: list[Config], client: MlflowClient, train_run_ids: list[str | None]
    ) -> None:
        self.method = cfgs[0].method.name
        self.states: list[dict] = []
        if self.method in LEARNING_METHODS:
            for cfg, train_run_id in zip(cfgs, train_run_ids, strict=True):
                _require(train_run_id, cfg.method.name, cfg.seed)
                self.states.append(q_network_state_of(client, train_run_id))

    def joint(self, indices: list[int]) -> Callable[[list], LapsPolicy]:
        """The policy of the laps of the seeds at these indices driven together: one forward
        pass of all their networks (`GreedyLaps`), or a baseline's, each lap its own."""
        if self.method not in LEARNING_METHODS:
            return each_lap(BASELINES[self.method])
        states = [self.states[k] for k in indices]
        return lambda envs: GreedyLaps(states)

    def alone(self, index: int) -> PolicyFactory:
        """The policy of the seed at this index on one lap (its video)."""
        if self.method not in LEARNING_METHODS:
            return BASELINES[self.method]
        policy = greedy_policy(self.states[index])
        return lambda env: policy
