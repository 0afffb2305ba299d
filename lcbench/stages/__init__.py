"""The train and test stages as MLflow runs: find, skip or resume, run, record.

A stage is identified by its config hash and stage tag, so repeating a command finds the run it
made: a finished one is skipped, an unfinished training run resumes from its checkpoint. This
is the only layer that knows both the agents and MLflow.
"""

from lcbench.stages.common import StageResult
from lcbench.stages.policy import load_greedy_policy, policy_factory
from lcbench.stages.test import evaluate_stage, evaluate_stages
from lcbench.stages.train import find_finished_train_run, train_stage

__all__ = [
    "StageResult",
    "evaluate_stage",
    "evaluate_stages",
    "find_finished_train_run",
    "load_greedy_policy",
    "policy_factory",
    "train_stage",
]
