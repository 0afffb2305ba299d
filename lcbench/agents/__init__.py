"""DQN on TorchRL and the non-learning baselines (rules only, keep lane, MOBIL)."""

from __future__ import annotations

from lcbench.agents.policies import BASELINES, Policy, greedy_policy


def load_greedy_policy(run_id: str, tracking_uri: str | None = None) -> Policy:
    """The greedy policy (obs dict -> action) of a finished train run, from its MLflow
    checkpoint; for other stages (report videos, ad-hoc looks)."""
    from lcbench import tracking

    client = tracking.connect(tracking.resolve_tracking_uri(tracking_uri))
    return greedy_policy(tracking.load_q_network(client, run_id))


__all__ = ["BASELINES", "Policy", "greedy_policy", "load_greedy_policy"]
