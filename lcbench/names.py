"""Every name that crosses a module boundary: methods, rewards, MLflow tags, metrics, artifacts.

The stages write these names and the report reads them; nothing else spells them out.
docs/contracts.md lists them for people.
"""

from __future__ import annotations

from lcbench.env.reward import REWARD_VARIANTS

# ----------------------------------------------------------------------------- methods, rewards
METHODS = ("dqn", "rule_dqn", "rules_only", "keep_lane", "mobil")
LEARNING_METHODS = ("dqn", "rule_dqn")
METHOD_LABELS = {
    "dqn": "DQN",
    "rule_dqn": "Rule-based DQN",
    "rules_only": "Rules only",
    "keep_lane": "Keep lane",
    "mobil": "MOBIL",
}
# The traffic cores (lcbench.env.config.TRAFFIC_CORES) as the report names their traffic.
CORE_LABELS = {"fast": "highway-env", "highway_env": "highway-env", "sumo": "SUMO"}
REWARDS = tuple(REWARD_VARIANTS)
NETWORKS = ("paper", "keras_as_run")  # the Q-network as the report has it, as Keras built it
# The learner's matrix products: float32 (the reference), or bfloat16 by autocast (a speed mode)
PRECISIONS = ("float32", "bfloat16")
# How the learner's update is computed in float32: the reference kernels (every committed run's
# bits), or fewer, larger ones that round differently (a speed mode, lcbench.agents.network)
KERNELS = ("reference", "fused")
STAGES = ("train", "test")

# ----------------------------------------------------------------------------- tags
TAG_PREFIX = "lcbench."
TAGS = {
    "method": "lcbench.method",
    "reward": "lcbench.reward",
    "rules": "lcbench.rules",
    "seed": "lcbench.seed",
    "stage": "lcbench.stage",
    "experiment": "lcbench.experiment",
    "world": "lcbench.world",
    "train_run_id": "lcbench.train_run_id",
    "test_core": "lcbench.test_core",  # a transfer test: the traffic core it was tested in
    "env": "lcbench.env",
    "config_hash": "lcbench.config_hash",
    # the CPU kind the run computed on (lcbench.semantics.cpu_kind): the learner's float
    # rounding differs between kinds, so runs are bitwise reproducible on their own kind only
    "cpu": "lcbench.cpu",
}
SEMANTICS_TAG = "lcbench.semantics"  # e.g. "env=1,learner=1" (lcbench/semantics.py)
# A train run copied from a finished run of a config with the same rewards (its run id):
# lcbench.stages.train, `tracking.reuse_equal_rewards`
COPIED_FROM_TAG = "lcbench.copied_from"
GIT_COMMIT_TAG = "lcbench.git_commit"
GIT_DIRTY_TAG = "lcbench.git_dirty"
VERSION_TAG_PREFIX = "lcbench.version."
REPORT_STAGE = "report"
ABLATION_EXPERIMENT_TAG = "lcbench.ablation_experiment"
# A hyperparameter search's runs (lcbench/hpo.py): the Optuna study and the trial number.
STUDY_TAG = "lcbench.study"
TRIAL_TAG = "lcbench.trial"

# ----------------------------------------------------------------------------- metrics
# Per-episode metrics, logged as "<stage>/<name>" with step = episode index.
# Both stages': what a lap did (a greedy test lap logs these alone).
LAP_METRICS = (
    "avg_speed_mph",
    "lane_changes",
    "lane_change_requests",
    "illegal_requests",
    "code_lane_changes",
    "collisions",
    "chain_collisions",
    "rule_vetoes",
    "decisions",
    "distance_m",
    "sensed_vehicles",
    "return",
)
# Training adds the learner's state at the episode's end.
EPISODE_METRICS = {"train": (*LAP_METRICS, "epsilon", "updates", "loss"), "test": LAP_METRICS}
# The env's running episode totals (info keys) behind the per-episode metrics of both stages.
EPISODE_INFO = {
    "avg_speed_mph": "episode_avg_speed_mph",
    "lane_changes": "episode_lane_changes",
    "lane_change_requests": "episode_lane_change_requests",
    "illegal_requests": "episode_illegal_requests",
    "code_lane_changes": "episode_code_lane_changes",
    "collisions": "episode_collisions",
    "chain_collisions": "episode_chain_collisions",
    "rule_vetoes": "episode_rule_vetoes",
    "decisions": "episode_decisions",
    "distance_m": "distance_m",
    "sensed_vehicles": "episode_sensed_vehicles",
}
EPISODE_SENTINEL = "train/decisions"
"""Logged for every training episode in the same call as its other metrics: which are logged."""


def metric(stage: str, name: str) -> str:
    return f"{stage}/{name}"


# A test run's summaries: (the per-episode metric, how its episodes are reduced): "mean", or
# "share_zero", the share of episodes in which it is 0 (the safety rate).
SAFETY_RATE = "test/safety_rate"
MEAN_SPEED = "test/mean_avg_speed_mph"
MEAN_LANE_CHANGES = "test/mean_lane_changes"
TEST_SUMMARIES = {
    SAFETY_RATE: ("collisions", "share_zero"),
    MEAN_SPEED: ("avg_speed_mph", "mean"),
    MEAN_LANE_CHANGES: ("lane_changes", "mean"),
    "test/mean_collisions": ("collisions", "mean"),
    "test/mean_return": ("return", "mean"),
}

# A sweep's parent run (lcbench/tracking/sweep.py): its stage (never train or test, so the report
# and the stages' searches never take it for a point), the hash it is found again by, the entry
# point that swept, and per session (step) how its points ended and how long it took.
SWEEP_STAGE = "sweep"
SWEEP_HASH_TAG = "lcbench.sweep_hash"
SWEEP_ENTRY_TAG = "lcbench.sweep_entry"
PARENT_RUN_TAG = "mlflow.parentRunId"  # MLflow's own: the UI nests a run under this one
SWEEP_POINTS = ("points", "finished", "skipped", "failed")
SWEEP_WALL = "sweep/wall_s"

# A training run's cost, logged once per training segment as "perf/<name>".
PERF_PREFIX = "perf/"
PERF_TOTALS = ("seconds", "cpu_seconds", "decisions", "updates")
PERF_SHARES = {
    "update": "Update",
    "simulation": "Simulation",
    "plumbing": "Acting, memories, bookkeeping",
    "checkpoint": "Checkpoints",
    "tracking": "MLflow",
    "other": "Other",
}

# ----------------------------------------------------------------------------- artifacts
CONFIG_ARTIFACT = "config.yaml"
CHECKPOINT_SLOTS = ("checkpoints/slot0.pt", "checkpoints/slot1.pt")
Q_NETWORK_ARTIFACT = "model/q_network.pt"
# The greedy policy as an MLflow Model (lcbench/stages/policy_model.py): the logged model's name,
# so `runs:/<train run id>/policy`, and the registry's default name for a chosen run's policy.
POLICY_MODEL = "policy"
REGISTERED_MODEL = "lcbench-rule-dqn"
TEST_RUN_ID_TAG = "lcbench.test_run_id"  # on a model version: the test run its metrics are from
TEST_LAP_ARTIFACT = "video/test_lap.gif"
# A results archive (lcbench/tracking/archive.py): the artifact folders it keeps (small ones),
# and the tag of an imported run, naming the run it was exported from.
ARCHIVE_ARTIFACTS = ("video",)
IMPORTED_TAG = "lcbench.imported_from"
