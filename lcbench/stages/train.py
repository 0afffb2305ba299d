"""The train stage: one MLflow run per (config, seed), resumed exactly after a kill.

A job may train several seeds of one config together (`seeds`): each is still its own run
with the whole contract (tags, params, hash, per-episode metrics, checkpoints, Q-network, and
at the end its greedy policy as an MLflow Model), found again and skipped when finished,
resumed from its own checkpoint after a kill; only the seeds whose runs are not finished
train, in one batched learner.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import logging

from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.agents.dqn import train_dqn
from lcbench.agents.network import precision_warning
from lcbench.config import Config, pool_mismatch
from lcbench.env.laps import joint_laps
from lcbench.env.reward import (
    INERT_WHILE_ZERO,
    REWARD_VARIANTS,
    differing_fields,
    reward_params,
    same_rewards,
)
from lcbench.errors import ConfigError, first_line
from lcbench.names import (
    COPIED_FROM_TAG,
    EPISODE_METRICS,
    EPISODE_SENTINEL,
    LEARNING_METHODS,
    PERF_PREFIX,
    metric,
)
from lcbench.process import configure_process
from lcbench.stages.common import StageResult, close_on_error, note_reuse
from lcbench.stages.policy_model import log_policy_model

log = logging.getLogger(__name__)
NEW = "new"  # `_open`'s word for a seed whose run is still to be started


def find_finished_train_run(client: MlflowClient, experiment_id: str, cfg: Config):
    run = tracking.find_run(client, experiment_id, tracking.identity_tags(cfg, "train"))
    return run if run is not None and run.info.status == "FINISHED" else None


def _not_started(run_id: str, cfg: Config, reason: str) -> StageResult:
    log.error("train seed %d not started here: %s", cfg.seed, reason)
    return StageResult(run_id, "not_started", reason=reason)


def _start_all(cfgs: list[Config], client: MlflowClient, experiment_id: str, labels: list[dict]):
    """New runs owned by this process (their episodes all still to log), started together (one
    wait for rivals, `tracking.start_owned_runs`), each a run or a StageResult."""
    specs = [
        (
            tracking.run_name(label, "train"),
            tracking.run_tags(cfg, label, "train"),
            tracking.identity_tags(cfg, "train"),
        )
        for cfg, label in zip(cfgs, labels, strict=True)
    ]
    out = []
    skip = all(cfg.tracking.skip_finished for cfg in cfgs)  # what `_open` did with finished runs
    for cfg, run in zip(
        cfgs, tracking.start_owned_runs(client, experiment_id, specs, skip), strict=True
    ):
        if isinstance(run, str):  # another process started the same run at the same moment
            out.append(_not_started(None, cfg, run))
            continue
        run.log_config(dataclasses.asdict(cfg))
        run.logged = set()
        out.append(run)
    return out


def _start(cfg: Config, client: MlflowClient, experiment_id: str, labels: dict):
    """A new run owned by this process (its episodes all still to log), or a StageResult."""
    return _start_all([cfg], client, experiment_id, [labels])[0], None


def _checkpoint_note(run: tracking.Run) -> str:
    problems = "; ".join(f"{slot} {why}" for slot, why in run.checkpoint_problems.items())
    return f" ({problems})" if problems else ""


def _open(cfg: Config, client: MlflowClient, experiment_id: str, labels: dict):
    """(StageResult if the run is done or driven elsewhere, NEW if it is still to start, else
    (run, checkpoint or None)) for one seed, as its first item. The run is held by this process
    (a lease, lcbench.tracking.lease) and `run.logged` holds the episodes already logged, which
    are never logged again."""
    existing = tracking.find_run(client, experiment_id, tracking.identity_tags(cfg, "train"))
    if existing is not None and existing.info.status == "FINISHED":
        if cfg.tracking.skip_finished:
            note_reuse(existing, "train")
            return StageResult(existing.info.run_id, "skipped"), None
        existing = None
    if existing is None:
        return NEW, None  # started with the job's other new runs (`_start_all`)
    run = tracking.claim_run(client, existing)
    if isinstance(run, str):  # a live process drives it: never two drivers of one run
        return _not_started(existing.info.run_id, cfg, run), None
    checkpoint = run.load_checkpoint()
    logged = run.logged_steps(EPISODE_SENTINEL)
    if checkpoint is None and (run.checkpoint_problems or logged):
        why = (
            f"train run {run.run_id} has no usable checkpoint{_checkpoint_note(run)} and"
            f" {len(logged)} episodes logged"
        )
        if not cfg.train.restart:
            run.release()
            return _not_started(
                run.run_id,
                cfg,
                f"{why}; not starting over (that would log them again): rerun with"
                " train.restart=true to start a new run and mark this one FAILED",
            ), None
        run.mark_restarted("a new run (train.restart=true)")  # FAILED first: not a rival
        new, _ = _start(cfg, client, experiment_id, labels)
        if isinstance(new, StageResult):
            return new, None
        run.set_tags({tracking.RESTARTED_BY_TAG: new.run_id})
        log.warning("%s: restarted as run %s (train.restart=true)", why, new.run_id)
        return new, None
    run.resume()
    if checkpoint is not None:  # episodes checkpointed but not yet logged before the kill
        missing = [r for r in checkpoint["records"] if r["episode"] not in logged]
        run.log_episodes(missing, "train", EPISODE_METRICS["train"])
        logged |= {r["episode"] for r in missing}
        run.save_q_network(checkpoint["q_network"])  # in case the kill cut its upload short
        log.info(
            "resuming train run %s at episode %d (seed %d) from %s%s",
            run.run_id,
            checkpoint["episode"],
            cfg.seed,
            run.checkpoint_slot,
            _checkpoint_note(run),
        )
    else:  # killed before its first checkpoint, maybe even before its params were in
        run.log_config(dataclasses.asdict(cfg))
        log.info(
            "resuming train run %s at episode 0 (seed %d): no checkpoint yet", run.run_id, cfg.seed
        )
    run.logged = logged
    return run, checkpoint


def equal_reward_source(cfg: Config, client: MlflowClient, experiment_id: str):
    """(run id, final checkpoint) of a finished train run that is `cfg`'s run too, or None:
    its config differs from `cfg` only in reward fields its training never used
    (`same_rewards` on the episode counts of its checkpoint, which holds every episode). The
    same rewards at every decision give the same transitions, updates and random draws, so
    the same run bit for bit (tested). Looked for: every named variant, with `cfg`'s values
    as overrides for all but some fields that can be inert (so a world's override is found)."""
    mine = reward_params(cfg.env.reward, cfg.env.reward_overrides)
    for variant, theirs in REWARD_VARIANTS.items():
        differ = differing_fields(mine, theirs)
        inert = [name for name in differ if name in INERT_WHILE_ZERO]
        for n in range(len(inert), -1, -1):
            for kept in itertools.combinations(inert, n):  # fields left at the variant's
                overrides = {k: getattr(mine, k) for k in differ if k not in kept}
                if (variant, overrides) == (cfg.env.reward, dict(cfg.env.reward_overrides)):
                    continue  # cfg's own hash: `_open` looked for it already
                other = reward_params(variant, overrides)
                run_id = _finished_with_reward(cfg, client, experiment_id, variant, overrides)
                if run_id is None or not same_rewards(mine, other, _logged_totals(client, run_id)):
                    continue  # its logged counts first: a checkpoint is tens of MB
                checkpoint = _final_checkpoint(client, run_id, cfg.train.episodes)
                if checkpoint is not None and same_rewards(mine, other, _totals(checkpoint)):
                    return run_id, checkpoint
    return None


COUNTS = sorted(set(INERT_WHILE_ZERO.values()))


def _finished_with_reward(cfg, client, experiment_id, variant: str, overrides: dict):
    """The id of `cfg`'s finished train run under another reward, or None."""
    other = copy.deepcopy(cfg)
    other.env.reward, other.env.reward_overrides = variant, overrides
    found = find_finished_train_run(client, experiment_id, other)
    return None if found is None else found.info.run_id


def _logged_totals(client: MlflowClient, run_id: str) -> dict[str, float]:
    """The counts of COUNTS a run logged, summed over its episodes (one never logged: absent)."""
    totals = {}
    for name in COUNTS:
        history = tracking.retry(client.get_metric_history, run_id, metric("train", name))
        if history:
            totals[name] = sum(m.value for m in history)
    return totals


def _final_checkpoint(client: MlflowClient, run_id: str, episodes: int) -> dict | None:
    """A finished run's checkpoint after its last episode, holding all of its episodes."""
    checkpoint = tracking.Run(client, run_id).load_checkpoint()
    if checkpoint is None or checkpoint["episode"] != episodes:
        return None
    return checkpoint if len(checkpoint["records"]) == episodes else None


def _totals(checkpoint: dict) -> dict[str, float]:
    return {name: sum(r[name] for r in checkpoint["records"]) for name in COUNTS}


def _copy_run(run: tracking.Run, cfg: Config, source_id: str, checkpoint: dict) -> StageResult:
    """Fill a new run with the source's final checkpoint, episodes, Q-network and policy. A
    copy stopped midway is resumed like a training run killed after its last episode."""
    state = {k: v for k, v in checkpoint.items() if k != "segment"}  # its cost: the source's
    try:
        run.set_tags({COPIED_FROM_TAG: source_id})
        run.save_checkpoint(state, state["q_network"])
        run.log_episodes(state["records"], "train", EPISODE_METRICS["train"])
    except BaseException as exc:
        close_on_error(run, exc)
        raise
    _log_policy(run, state["q_network"], cfg.train.episodes - 1)
    run.finish()
    why = f"copied from run {source_id}: its training never fired a reward term the two differ in"
    return StageResult(run.run_id, "copied", state["records"], reason=why)


def _log_policy(run: tracking.Run, q_network: dict, step: int) -> None:
    """The trained greedy policy as the run's MLflow Model, before the run is FINISHED: a run
    stopped here resumes at its last checkpoint and logs it then."""
    try:
        run.check_lease()
        log_policy_model(run.client, run.run_id, q_network, step)
    except tracking.LeaseLost:
        raise
    except Exception as exc:
        run.release()  # left RUNNING with its checkpoints, for the rerun to resume
        raise tracking.TrackingError(
            f"train run {run.run_id}: could not log its policy as an MLflow Model"
            f" ({first_line(exc)}); its checkpoints are stored: rerun the same command to"
            " finish it"
        ) from exc


def train_stages(
    cfgs: list[Config],
    client: MlflowClient,
    experiment_id: str,
    labels: list[dict],
    progress: bool = True,
    warn: bool = True,
) -> list[StageResult]:
    """Train the agents of one job (`cfgs` differ in `seed`, and may in what
    `lcbench.config.pool_mismatch` allows), each as its own run.
    `warn`: say it before training if the precision will be slow here (once per call)."""
    mismatch = pool_mismatch(cfgs)
    if mismatch is not None:  # before any run is opened
        raise ConfigError(mismatch)
    if cfgs[0].method.name not in LEARNING_METHODS:
        return [StageResult(None, "not_applicable") for _ in cfgs]
    if len(cfgs) > 1 and not joint_laps(cfgs[0].env):  # SUMO: one lap at a time, seed by seed
        results: list[StageResult] = []
        for cfg, label in zip(cfgs, labels, strict=True):
            trained = any(r.status in ("finished", "failed") for r in results)  # and warned
            results += train_stages(
                [cfg], client, experiment_id, [label], progress, warn and not trained
            )
        return results
    configure_process(cfgs[0].threads)
    results: list[StageResult | None] = [None] * len(cfgs)
    todo, runs, resumes = [], [], []
    opened = [
        _open(cfg, client, experiment_id, label) for cfg, label in zip(cfgs, labels, strict=True)
    ]
    new = [i for i, (run, _) in enumerate(opened) if run is NEW]
    sources = {}
    if cfgs[0].tracking.skip_finished and cfgs[0].tracking.reuse_equal_rewards:
        sources = {i: equal_reward_source(cfgs[i], client, experiment_id) for i in new}
    started = _start_all([cfgs[i] for i in new], client, experiment_id, [labels[i] for i in new])
    for i, run in zip(new, started, strict=True):
        if sources.get(i) is not None and not isinstance(run, StageResult):
            run = _copy_run(run, cfgs[i], *sources[i])
        opened[i] = run, None
    for i, (run, checkpoint) in enumerate(opened):
        if isinstance(run, StageResult):
            results[i] = run
        else:
            todo.append(i)
            runs.append(run)
            resumes.append(checkpoint)
    if not todo:
        return results
    slow = precision_warning(cfgs[0].agent.precision, cfgs[0].device)
    if slow and warn:
        log.warning(slow)
    for run, checkpoint in zip(runs, resumes, strict=True):
        if checkpoint is not None and "segment" in checkpoint:  # the cost of the segment that
            segment = checkpoint["segment"]  # made it, which stopped before it could log it
            _log_segment(run, segment["perf"], segment["first_episode"])
    trackers = [run.seconds for run in runs]

    def on_checkpoint(agent: int, state: dict, new_records: list[dict]) -> None:
        run = runs[agent]
        # episodes logged before (a resume from an older slot re-runs them) are not logged again
        new_records = [r for r in new_records if r["episode"] not in run.logged]
        if "segment" in state:
            _with_tracking(state["segment"]["perf"], run, trackers[agent])
        try:
            run.check_lease()  # taken over by another process: stop without writing
            run.save_checkpoint(state, state["q_network"])
            run.log_episodes(new_records, "train", EPISODE_METRICS["train"])
            run.logged.update(r["episode"] for r in new_records)
        except tracking.LeaseLost:
            raise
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

    try:
        learner, records, timings = train_dqn(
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
        timing = _with_tracking(timings[agent], run, trackers[agent])
        _log_segment(run, timing, resumes[agent]["episode"] if resumes[agent] else 0)
        _log_policy(run, learner.q_network(agent), cfgs[i].train.episodes - 1)
        run.finish()
        results[i] = StageResult(run.run_id, "finished", records[agent], timing=timing)
    return results


def _with_tracking(timing: dict, run: tracking.Run, tracker_start: float) -> dict:
    """`timing` (a segment's, `timing_summary`) with the store's part of it: all of the run's
    store calls this segment, and those since training began (in checkpoints: the rest of
    the checkpoint time is building them and torch.save)."""
    timing["tracking_seconds_in_checkpoints"] = run.seconds - tracker_start
    timing["tracking_seconds"] = run.seconds
    timing["share_tracking"] = run.seconds / timing["seconds"] if timing["seconds"] else 0.0
    return timing


def _log_segment(run: tracking.Run, timing: dict, first_episode: int) -> None:
    """A training segment's cost as `perf/*` at the step of its first episode: a run killed
    and resumed has one per segment, which the report sums. Logged by the segment itself when
    it ends, else (killed) by the next from its checkpoint, up to that checkpoint: the time
    after it was lost and trained again."""
    if timing.get("decisions"):
        run.log_summary({f"{PERF_PREFIX}{k}": v for k, v in timing.items()}, step=first_episode)


def train_stage(
    cfg: Config, client: MlflowClient, experiment_id: str, labels: dict, progress: bool = True
) -> StageResult:
    """Train one seed (the K = 1 case of `train_stages`)."""
    return train_stages([cfg], client, experiment_id, [labels], progress)[0]
