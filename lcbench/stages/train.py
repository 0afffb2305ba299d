"""The train stage: one MLflow run per (config, seed), resumed exactly after a kill.

A job may train several seeds of one config together (`seeds`): each is still its own run
with the whole contract (tags, params, hash, per-episode metrics, checkpoints, Q-network),
found again and skipped when finished, resumed from its own checkpoint after a kill; only the
seeds whose runs are not finished train, in one batched learner.
"""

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


def _open(cfg: Config, client: MlflowClient, experiment_id: str, labels: dict):
    """(StageResult if the run is done, else (run, checkpoint or None)) for one seed."""
    existing = tracking.find_run(client, experiment_id, tracking.identity_tags(cfg, "train"))
    if existing is not None and existing.info.status == "FINISHED":
        if cfg.tracking.skip_finished:
            note_reuse(existing, "train")
            return StageResult(existing.info.run_id, "skipped"), None
        existing = None
    config = dataclasses.asdict(cfg)
    if existing is None:
        tags = tracking.run_tags(cfg, labels, "train")
        run = tracking.start_run(client, experiment_id, tracking.run_name(labels, "train"), tags)
        run.log_config(config)
        return run, None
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
    log.info("resuming train run %s at episode %d (seed %d)", run.run_id, start, cfg.seed)
    return run, checkpoint


def train_stages(
    cfgs: list[Config],
    client: MlflowClient,
    experiment_id: str,
    labels: list[dict],
    progress: bool = True,
) -> list[StageResult]:
    """Train the seeds of one config (`cfgs` differ in `seed` only), each as its own run."""
    if cfgs[0].method.name not in LEARNING_METHODS:
        return [StageResult(None, "not_applicable") for _ in cfgs]
    configure_process(cfgs[0].threads)
    results: list[StageResult | None] = [None] * len(cfgs)
    todo, runs, resumes = [], [], []
    for i, (cfg, label) in enumerate(zip(cfgs, labels, strict=True)):
        opened, checkpoint = _open(cfg, client, experiment_id, label)
        if isinstance(opened, StageResult):
            results[i] = opened
        else:
            todo.append(i)
            runs.append(opened)
            resumes.append(checkpoint)
    if not todo:
        return results

    def on_checkpoint(agent: int, state: dict, new_records: list[dict]) -> None:
        run = runs[agent]
        try:
            run.save_checkpoint(state, state["q_network"])
            run.log_episodes(new_records, "train", EPISODE_METRICS["train"])
        except Exception as exc:
            raise tracking.TrackingError(
                f"lost the tracking store after episode {state['episode']} ({first_line(exc)});"
                f" run {run.run_id} keeps its last stored checkpoint: rerun the same command to"
                " resume"
            ) from exc

    failures: dict[int, Exception] = {}

    def on_done(agent: int, error: Exception | None) -> None:
        if error is None:
            return
        failures[agent] = error
        log.error("train run %s: %s", runs[agent].run_id, error)
        runs[agent].finish("FAILED")

    trackers = [run.seconds for run in runs]
    try:
        _, records, timings = train_dqn(
            [cfgs[i] for i in todo], on_checkpoint, resumes, progress=progress, on_done=on_done
        )
    except BaseException as exc:
        for agent, run in enumerate(runs):
            if agent not in failures:
                close_on_error(run, exc)
        raise
    for agent, (i, run) in enumerate(zip(todo, runs, strict=True)):
        if agent in failures:
            results[i] = StageResult(run.run_id, "failed", records[agent])
            continue
        timing = timings[agent]
        # the store's share of the checkpoint time (the rest is building and torch.save)
        timing["tracking_seconds_in_checkpoints"] = run.seconds - trackers[agent]
        timing["tracking_seconds"] = run.seconds
        timing["share_tracking"] = run.seconds / timing["seconds"] if timing["seconds"] else 0.0
        if timing.get("decisions"):  # throughput of this segment (step = its first episode)
            first = resumes[agent]["episode"] if resumes[agent] else 0
            run.log_summary({f"{PERF_PREFIX}{k}": v for k, v in timing.items()}, step=first)
        run.finish()
        results[i] = StageResult(run.run_id, "finished", records[agent], timing=timing)
    return results


def train_stage(
    cfg: Config, client: MlflowClient, experiment_id: str, labels: dict, progress: bool = True
) -> StageResult:
    """Train one seed (the K = 1 case of `train_stages`)."""
    return train_stages([cfg], client, experiment_id, [labels], progress)[0]
