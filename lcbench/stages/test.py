"""The test stage: greedy test laps of a trained run, or of a baseline, as one MLflow run.

`test.traffic_core` tests a policy in another traffic core than the one it trained in (a
transfer test): the same train run, found by its train config hash, driven in the other
traffic; the test run is tagged with that core and hashed with it.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
from pathlib import Path

from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.agents.evaluate import run_laps, summarize
from lcbench.config import Config, env_under_test, pool_mismatch, transfer_core
from lcbench.env.laps import episode_seed, joint_laps, make_laps
from lcbench.errors import ConfigError
from lcbench.names import EPISODE_METRICS, PERF_PREFIX, TAGS, TEST_LAP_ARTIFACT, TEST_SUMMARIES
from lcbench.process import configure_process
from lcbench.stages.common import StageResult, close_on_error, note_reuse
from lcbench.stages.policy import LapsPolicies, PolicyFactory
from lcbench.timing import Stopwatch

log = logging.getLogger(__name__)


def _open(
    cfg: Config, client: MlflowClient, experiment_id: str, train_run_id: str | None
) -> tuple[dict, StageResult | None]:
    """The test run's identity, and a StageResult if it is done or driven elsewhere (an
    interrupted test run is marked KILLED: test runs are short, it starts over)."""
    identity = tracking.identity_tags(cfg, "test")
    if train_run_id is not None:
        identity[TAGS["train_run_id"]] = train_run_id
    existing = tracking.find_run(client, experiment_id, identity)
    if existing is not None and existing.info.status == "FINISHED":
        if cfg.tracking.skip_finished:
            note_reuse(existing, "test")
            found = {k: v for k, v in existing.data.metrics.items() if k in TEST_SUMMARIES}
            return identity, StageResult(existing.info.run_id, "skipped", summary=found)
    elif existing is not None:
        old = tracking.claim_run(client, existing)
        if isinstance(old, str):  # a live process is running this test: never two
            log.error("test of seed %d not started here: %s", cfg.seed, old)
            return identity, StageResult(existing.info.run_id, "not_started", reason=old)
        old.finish("KILLED")
    return identity, None


def _spec(cfg: Config, labels: dict, identity: dict) -> tuple[str, dict, dict]:
    """A new test run's name, tags and identity (`tracking.start_owned_runs`)."""
    train_run_id = identity.get(TAGS["train_run_id"])
    extra = {"train_run_id": train_run_id} if train_run_id else {}
    if transfer_core(cfg) is not None:
        extra["test_core"] = transfer_core(cfg)
        log.info(
            "testing seed %d in traffic_core=%s (trained in %s)",
            cfg.seed,
            transfer_core(cfg),
            cfg.env.traffic_core,
        )
    tags = tracking.run_tags(cfg, labels, "test", **extra)
    return tracking.run_name(labels, "test"), tags, identity


def evaluate_stages(
    cfgs: list[Config],
    client: MlflowClient,
    experiment_id: str,
    labels: list[dict],
    train_run_ids: list[str | None],
    progress: bool = True,
) -> list[StageResult]:
    """Greedy test episodes of the agents of one job (`cfgs` differ in the seed, and may in
    what `lcbench.config.pool_mismatch` allows), each agent's as its own run, of its trained
    run (`train_run_ids`) or of a non-learning method. Their laps are driven together (one
    traffic core, one forward pass of all networks, each lap with its agent's env config) and
    give each agent what its laps give alone (tested); SUMO tests seed by seed."""
    mismatch = pool_mismatch(cfgs)
    if mismatch is not None:  # before any run is opened
        raise ConfigError(mismatch)
    if len(cfgs) > 1 and not joint_laps(env_under_test(cfgs[0])):
        return [
            evaluate_stages([c], client, experiment_id, [lab], [t], progress)[0]
            for c, lab, t in zip(cfgs, labels, train_run_ids, strict=True)
        ]
    configure_process(cfgs[0].threads)
    results: list[StageResult | None] = [None] * len(cfgs)
    todo, identities = [], []
    for i, (cfg, train_run_id) in enumerate(zip(cfgs, train_run_ids, strict=True)):
        identity, done = _open(cfg, client, experiment_id, train_run_id)
        if done is not None:
            results[i] = done
        else:
            todo.append(i)
            identities.append(identity)
    if not todo:
        return results
    # Load the policies first: a missing checkpoint fails before any run or simulation starts.
    policies = LapsPolicies([cfgs[i] for i in todo], client, [train_run_ids[i] for i in todo])
    specs = [
        _spec(cfgs[i], labels[i], identity) for i, identity in zip(todo, identities, strict=True)
    ]
    runs, driven = [], []  # driven: indices into todo of the runs started here
    skip = all(cfgs[i].tracking.skip_finished for i in todo)  # what `_open` did with finished runs
    for k, run in enumerate(tracking.start_owned_runs(client, experiment_id, specs, skip)):
        if isinstance(run, str):  # another process started the same test at the same moment
            log.error("test of seed %d not started here: %s", cfgs[todo[k]].seed, run)
            results[todo[k]] = StageResult(None, "not_started", reason=run)
            continue
        runs.append(run)
        driven.append(k)
    if not runs:
        return results
    try:
        for k, run in zip(driven, runs, strict=True):
            run.log_config(dataclasses.asdict(cfgs[todo[k]]))
        seeds = [cfgs[todo[k]].seed for k in driven]
        watch = Stopwatch()
        with watch("laps"):
            laps = make_laps([env_under_test(cfgs[todo[k]]) for k in driven], seeds, "test")
            try:
                policy = policies.joint(driven)
                laps_records = run_laps(laps, policy, cfgs[0].test.episodes, progress)
            finally:
                laps.close()
    except BaseException as exc:
        for run in runs:
            close_on_error(run, exc)
        raise
    first_error: BaseException | None = None
    for n, (k, run, records) in enumerate(zip(driven, runs, laps_records, strict=True)):
        cfg = cfgs[todo[k]]
        try:
            with watch(run.run_id):
                run.check_lease()  # taken over meanwhile: its new owner logs the episodes
                run.log_episodes(records, "test", EPISODE_METRICS["test"])
                summary = summarize(records)
                run.log_summary(summary)
                if cfg.test.video:
                    log_test_lap(cfg, run, policies.alone(k))
            run.log_summary(_cost(watch, run.run_id, len(runs)))
        except Exception as exc:  # the other seeds' runs are still logged
            close_on_error(run, exc)
            first_error = first_error or exc
            continue
        except BaseException as exc:  # interrupted: no more logging
            for rest in runs[n:]:
                close_on_error(rest, exc)
            raise
        run.finish()
        results[todo[k]] = StageResult(run.run_id, "finished", records, summary)
    if first_error is not None:
        raise first_error
    return results


def _cost(watch: Stopwatch, run_id: str, laps: int) -> dict[str, float]:
    """A test run's cost (`perf/seconds`, `perf/cpu_seconds`): its share of the laps driven
    together and its own logging and video, so the runs' costs add up to the stage's."""
    return {
        f"{PERF_PREFIX}seconds": watch.wall["laps"] / laps + watch.wall[run_id],
        f"{PERF_PREFIX}cpu_seconds": watch.cpu["laps"] / laps + watch.cpu[run_id],
    }


def evaluate_stage(
    cfg: Config,
    client: MlflowClient,
    experiment_id: str,
    labels: dict,
    train_run_id: str | None = None,
    progress: bool = True,
) -> StageResult:
    """Greedy test episodes of a trained run, or of a non-learning method, as one run (the
    K = 1 case of `evaluate_stages`)."""
    return evaluate_stages([cfg], client, experiment_id, [labels], [train_run_id], progress)[0]


def log_test_lap(cfg: Config, run: tracking.Run, make_policy: PolicyFactory) -> None:
    """The start of the first test lap as a GIF artifact, rendered by highway-env (headless)."""
    from lcbench.env.video import record_episode

    with tempfile.TemporaryDirectory() as tmp:
        path = record_episode(
            make_policy,
            Path(tmp) / Path(TEST_LAP_ARTIFACT).name,
            config=env_under_test(cfg).as_dict(),
            seed=episode_seed(cfg.seed, "test", 0),
            max_seconds=cfg.test.video_seconds,
            fps=cfg.test.video_fps,
        )
        run.log_artifact(path, str(Path(TEST_LAP_ARTIFACT).parent))
