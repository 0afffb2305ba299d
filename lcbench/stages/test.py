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
from lcbench.agents.evaluate import run_episodes, summarize
from lcbench.config import Config, env_under_test, transfer_core
from lcbench.env.laps import episode_seed
from lcbench.names import EPISODE_METRICS, TAGS, TEST_LAP_ARTIFACT, TEST_SUMMARIES
from lcbench.process import configure_process
from lcbench.stages.common import StageResult, close_on_error, note_reuse
from lcbench.stages.policy import PolicyFactory, policy_factory

log = logging.getLogger(__name__)


def evaluate_stage(
    cfg: Config,
    client: MlflowClient,
    experiment_id: str,
    labels: dict,
    train_run_id: str | None = None,
    progress: bool = True,
) -> StageResult:
    """Greedy test episodes of a trained run, or of a non-learning method, as one run."""
    configure_process(cfg.threads)
    identity = tracking.identity_tags(cfg, "test")
    if train_run_id is not None:
        identity[TAGS["train_run_id"]] = train_run_id
    existing = tracking.find_run(client, experiment_id, identity)
    if existing is not None and existing.info.status == "FINISHED":
        if cfg.tracking.skip_finished:
            note_reuse(existing, "test")
            found = {k: v for k, v in existing.data.metrics.items() if k in TEST_SUMMARIES}
            return StageResult(existing.info.run_id, "skipped", summary=found)
    elif existing is not None:  # an interrupted test run: test runs are short, start over
        old = tracking.claim_run(client, existing)
        if isinstance(old, str):  # a live process is running this test: never two
            log.error("test of seed %d not started here: %s", cfg.seed, old)
            return StageResult(existing.info.run_id, "not_started", reason=old)
        old.finish("KILLED")
    # Load the policy first: a missing checkpoint fails before any run or simulation starts.
    make_policy = policy_factory(cfg, client, train_run_id)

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
    name = tracking.run_name(labels, "test")
    run = tracking.start_owned_run(client, experiment_id, name, tags, identity)
    if isinstance(run, str):  # another process started the same test at the same moment
        log.error("test of seed %d not started here: %s", cfg.seed, run)
        return StageResult(None, "not_started", reason=run)
    try:
        run.log_config(dataclasses.asdict(cfg))
        env = env_under_test(cfg)
        records = run_episodes(env, make_policy, cfg.seed, cfg.test.episodes, progress)
        run.check_lease()  # taken over meanwhile: its new owner logs the episodes
        run.log_episodes(records, "test", EPISODE_METRICS["test"])
        summary = summarize(records)
        run.log_summary(summary)
        if cfg.test.video:
            log_test_lap(cfg, run, make_policy)
    except BaseException as exc:
        close_on_error(run, exc)
        raise
    run.finish()
    return StageResult(run.run_id, "finished", records, summary)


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
