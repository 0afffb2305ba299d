"""The train and test stages as MLflow runs: find, skip or resume, run, record.

A stage is identified by its config hash and stage tag, so repeating a command finds the run
it made: a finished one is skipped, an unfinished training run resumes from its checkpoint.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.agents.dqn import train_dqn
from lcbench.agents.envs import episode_seed
from lcbench.agents.evaluate import run_episodes, summarize
from lcbench.agents.policies import BASELINES, greedy_policy
from lcbench.config import LEARNING_METHODS, env_kwargs

log = logging.getLogger(__name__)
SENTINEL = "train/decisions"  # every episode logs it, in the same call as its other metrics
VIDEO_METHODS = ("dqn", "rule_dqn", "keep_lane")  # policies that need only the observation


@dataclass
class StageResult:
    run_id: str | None
    status: str  # "finished", "skipped" (found finished), "not_applicable"
    records: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)


def _identity(cfg: dict, stage: str) -> dict[str, str]:
    return {"lcbench.config_hash": tracking.config_hash(cfg, stage), "lcbench.stage": stage}


def find_finished_train_run(client: MlflowClient, experiment_id: str, cfg: dict):
    run = tracking.find_run(client, experiment_id, _identity(cfg, "train"))
    return run if run is not None and run.info.status == "FINISHED" else None


def train_stage(
    cfg: dict, client: MlflowClient, experiment_id: str, labels: dict, progress: bool = True
) -> StageResult:
    """Train a learning method, or skip (non-learning methods, or a finished run found)."""
    if cfg["method"]["name"] not in LEARNING_METHODS:
        return StageResult(None, "not_applicable")
    existing = tracking.find_run(client, experiment_id, _identity(cfg, "train"))
    if existing is not None and existing.info.status == "FINISHED":
        if cfg["tracking"]["skip_finished"]:
            return StageResult(existing.info.run_id, "skipped")
        existing = None
    checkpoint = None
    if existing is not None:
        run = tracking.resume_run(client, existing.info.run_id)
        checkpoint = run.load_checkpoint()
        if checkpoint is not None:  # episodes checkpointed but not yet logged before the kill
            logged = run.logged_steps(SENTINEL)
            missing = [r for r in checkpoint["records"] if r["episode"] not in logged]
            run.log_episodes(missing, "train", tracking.EPISODE_METRICS["train"])
            run.save_q_network(checkpoint["q_network"])  # in case the kill cut its upload short
        else:  # killed before its first checkpoint, maybe even before its params were in
            run.log_config(cfg)
        start = checkpoint["episode"] if checkpoint else 0
        log.info("resuming train run %s at episode %d", run.run_id, start)
    else:
        tags = tracking.run_tags(cfg, labels, "train")
        run = tracking.start_run(client, experiment_id, tracking.run_name(labels, "train"), tags)
        run.log_config(cfg)

    def on_checkpoint(state: dict, new_records: list[dict]) -> None:
        try:
            run.save_checkpoint(state, state["q_network"])
            run.log_episodes(new_records, "train", tracking.EPISODE_METRICS["train"])
        except Exception as exc:
            raise tracking.TrackingError(
                f"lost the tracking store after episode {state['episode']} ({_first_line(exc)});"
                f" run {run.run_id} keeps its last stored checkpoint: rerun the same command to"
                " resume"
            ) from exc

    tracking_before = run.seconds
    try:
        _, records, timing = train_dqn(cfg, on_checkpoint, resume=checkpoint, progress=progress)
    except BaseException as exc:
        _close(run, exc)
        raise
    # the store's share of train_dqn's checkpoint time (the rest is building and torch.save)
    timing["tracking_seconds_in_checkpoints"] = run.seconds - tracking_before
    timing["tracking_seconds"] = run.seconds
    timing["share_tracking"] = run.seconds / timing["seconds"] if timing.get("seconds") else 0.0
    if timing.get("decisions"):  # throughput of this session (step = its first episode)
        first = checkpoint["episode"] if checkpoint else 0
        run.log_summary({f"perf/{k}": v for k, v in timing.items()}, step=first)
    run.finish()
    return StageResult(run.run_id, "finished", records, timing=timing)


def evaluation_policy_factory(cfg: dict, client: MlflowClient, train_run_id: str | None):
    """`env -> policy` for the method; a learned one is loaded from its run's checkpoint."""
    name = cfg["method"]["name"]
    if name in LEARNING_METHODS:
        if train_run_id is None:
            raise tracking.TrackingError(
                f"no finished train run for method={name} seed={cfg['seed']} with this config;"
                " run pipelines.train first or set test.train_run_id"
            )
        q_network = tracking.load_q_network(client, train_run_id)
        policy = greedy_policy(q_network)
        return lambda env: policy
    return BASELINES[name]


def evaluate_stage(
    cfg: dict,
    client: MlflowClient,
    experiment_id: str,
    labels: dict,
    train_run_id: str | None = None,
    progress: bool = True,
) -> StageResult:
    """Greedy test episodes of a trained run, or of a non-learning method, as one run."""
    torch.set_num_threads(cfg["threads"])
    identity = _identity(cfg, "test")
    if train_run_id is not None:
        identity["lcbench.train_run_id"] = train_run_id
    existing = tracking.find_run(client, experiment_id, identity)
    if existing is not None and existing.info.status == "FINISHED":
        if cfg["tracking"]["skip_finished"]:
            return StageResult(existing.info.run_id, "skipped")
    elif existing is not None:  # an interrupted test run: test runs are short, start over
        tracking.resume_run(client, existing.info.run_id).finish("KILLED")
    # Load the policy first: a missing checkpoint fails before any run or simulation starts.
    make_policy = evaluation_policy_factory(cfg, client, train_run_id)

    extra = {"train_run_id": train_run_id} if train_run_id else {}
    tags = tracking.run_tags(cfg, labels, "test", **extra)
    run = tracking.start_run(client, experiment_id, tracking.run_name(labels, "test"), tags)
    try:
        run.log_config(cfg)
        records = run_episodes(
            cfg["env"], make_policy, cfg["seed"], cfg["test"]["episodes"], progress
        )
        run.log_episodes(records, "test", tracking.EPISODE_METRICS["test"])
        summary = summarize(records)
        run.log_summary(summary)
        if cfg["test"]["video"]:
            _log_video(cfg, run, make_policy)
    except BaseException as exc:
        _close(run, exc)
        raise
    run.finish()
    return StageResult(run.run_id, "finished", records, summary)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _close(run: tracking.Run, exc: BaseException) -> None:
    """Mark a run that stops on an error, if the store still answers (the error matters more)."""
    try:
        run.finish("KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
    except Exception:
        pass


def _log_video(cfg: dict, run: tracking.Run, make_policy) -> None:
    """Half a minute of the first test episode, rendered by highway-env."""
    if cfg["method"]["name"] not in VIDEO_METHODS:
        return
    from lcbench.env.video import record_episode

    with tempfile.TemporaryDirectory() as tmp:
        path = record_episode(
            make_policy(None),
            Path(tmp) / "test_episode.mp4",
            config=env_kwargs(cfg["env"]),
            seed=episode_seed(cfg["seed"], "test", 0),
        )
        run._call(run.client.log_artifact, run.run_id, str(path), "video")
