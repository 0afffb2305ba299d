"""DQN on TorchRL and the non-learning baselines (rules only, keep lane, MOBIL); no MLflow here."""

from __future__ import annotations

from lcbench.agents.policies import BASELINES, Policy, greedy_policy

__all__ = ["BASELINES", "Policy", "greedy_policy"]
