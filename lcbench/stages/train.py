"""The train stage: one MLflow run per (config, seed), resumed exactly after a kill."""

from __future__ import annotations

import dataclasses
import logging

from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.agents.dqn import train_dqn
from lcbench.config import Config
from lcbench.errors import first_line
from lcbench.names import EPISODE_METRICS, EPISODE_SENTINEL, LEARNING_METHODS, PERF_PREFIX
from lcbench.process import configure_process
from lcbench.stages.common import StageResult, close_on_error, note_reuse

log = logging.getLogger(__name__)


def find_finished_train_run(client: MlflowClient, experiment_id: str, cfg: Config):
    run = tracking.find_run(client, experiment_id, tracking.identity_tags(cfg, "train"))
    return run if run is not None and run.info.status == "FINISHED" else None


def train_stage(
    cfg: Config, client: MlflowClient, experiment_id: str, labels: dict, progress: bool = True
) -> StageResult:
    """Train a learning method, or skip (non-learning methods, or a finished run found)."""
    if cfg.method.name not in LEARNING_METHODS:
        return StageResult(None, "not_applicable")
    configure_process(cfg.threads)
    existing = tracking.find_run(client, experiment_id, tracking.identity_tags(cfg, "train"))
    if existing is not None and existing.info.status == "FINISHED":
        if cfg.tracking.skip_finished:
            note_reuse(existing, "train")
            return StageResult(existing.info.run_id, "skipped")
        existing = None
    checkpoint = None
    config = dataclasses.asdict(cfg)
    if existing is not None:
        run = tracking.resume_run(client, existing.info.run_id)
        checkpoint = run.load_checkpoint()
        if checkpoint is not None:  # episodes checkpointed but not yet logged before the kill
            logged = run.logged_steps(EPISODE_SENTINEL)
            missing = [r for r in checkpoint["records"] if r["episode"] not in logged]
            run.log_episodes(missing, "train", EPISODE_METRICS["train"])
            run.save_q_network(checkpoint["q_network"])  # in case the kill cut its upload short
        else:  # killed before its first checkpoint, maybe even before its params were in
            run.log_config(config)
        start = checkpoint["episode"] if checkpoint else 0
        log.info("resuming train run %s at episode %d", run.run_id, start)
    else:
        tags = tracking.run_tags(cfg, labels, "train")
        run = tracking.start_run(client, experiment_id, tracking.run_name(labels, "train"), tags)
        run.log_config(config)

    def on_checkpoint(state: dict, new_records: list[dict]) -> None:
        try:
            run.save_checkpoint(state, state["q_network"])
            run.log_episodes(new_records, "train", EPISODE_METRICS["train"])
        except Exception as exc:
            raise tracking.TrackingError(
                f"lost the tracking store after episode {state['episode']} ({first_line(exc)});"
                f" run {run.run_id} keeps its last stored checkpoint: rerun the same command to"
                " resume"
            ) from exc

    tracking_before = run.seconds
    try:
        _, records, timing = train_dqn(cfg, on_checkpoint, resume=checkpoint, progress=progress)
    except BaseException as exc:
        close_on_error(run, exc)
        raise
    # the store's share of train_dqn's checkpoint time (the rest is building and torch.save)
    timing["tracking_seconds_in_checkpoints"] = run.seconds - tracking_before
    timing["tracking_seconds"] = run.seconds
    timing["share_tracking"] = run.seconds / timing["seconds"] if timing.get("seconds") else 0.0
    if timing.get("decisions"):  # throughput of this session (step = its first episode)
        first = checkpoint["episode"] if checkpoint else 0
        run.log_summary({f"{PERF_PREFIX}{k}": v for k, v in timing.items()}, step=first)
    run.finish()
    return StageResult(run.run_id, "finished", records, timing=timing)
