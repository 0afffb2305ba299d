"""`python -m pipelines.train`: train a method (and, by default, test it) into MLflow.

    python -m pipelines.train method=rule_dqn seed=3
    python -m pipelines.train --multirun experiment=paper_table

Non-learning methods (rules_only, keep_lane, mobil) have no training; for them this runs the
test stage only.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from lcbench.config import Config, per_seed
from lcbench.stages import evaluate_stages
from lcbench.stages.train import train_stages
from lcbench.tracking import run_labels
from pipelines._common import (
    CONF_DIR,
    RunFailed,
    command,
    compose_config,
    open_store,
    precheck,
    run_job,
    summarized_sweep,
    to_config,
)
from pipelines._sweep import point_result

log = logging.getLogger("lcbench")


def job_configs(cfg: Config) -> list[Config]:
    """The config of each run of the job: one per seed, of its configuration and of each one
    its `pool` names (composed from the job's overrides with that override in place of its
    key's; lcbench refuses, in one line, one that cannot share the job's learner and road)."""
    cfgs = per_seed(cfg)
    if not cfg.pool:
        return cfgs
    own = [o for o in HydraConfig.get().overrides.task if _key(o) not in ("pool", "seed", "seeds")]
    for member in cfg.pool:
        overrides = [o for o in own if _key(o) != _key(member)] + [member]
        composed = to_config(compose_config("config", overrides))
        job = dataclasses.replace(
            composed, seed=cfg.seed, seeds=cfg.seeds, tracking=cfg.tracking, progress=cfg.progress
        )
        cfgs += per_seed(job)
    return cfgs


def _member(cfg: Config, cfgs: list[Config]) -> str:
    """A configuration's name among the job's: its method, and its reward where they differ."""
    rewards = {c.env.reward for c in cfgs}
    return cfg.method.name + (f" reward={cfg.env.reward}" if len(rewards) > 1 else "")


def _key(override: str) -> str:
    return override.partition("=")[0].lstrip("+~")


def train_and_test(cfg: Config, choices: dict) -> dict:
    """Train the job's seeds together (each its own run), then test the trained ones together."""
    client, experiment_id, uri = open_store(cfg)
    cfgs = job_configs(cfg)
    labels = [run_labels(c, env_name=choices.get("env") or "custom") for c in cfgs]
    trains = train_stages(cfgs, client, experiment_id, labels, progress=cfg.progress)
    result = {"tracking_uri": uri, "runs": []}
    failed, statuses, summaries, tested, by_member = [], [], [], [], []
    for k, (c, train) in enumerate(zip(cfgs, trains, strict=True)):
        who = f"{_member(c, cfgs)} seed {c.seed}" if cfg.pool else f"seed {c.seed}"
        entry = {"seed": c.seed, "train": {"run_id": train.run_id, "status": train.status}}
        if cfg.pool:
            entry["method"] = c.method.name
        result["runs"].append(entry)
        statuses.append(train.status)
        if train.status == "finished":
            log.info("train run %s (%s) finished: %s", train.run_id, who, train.timing)
        elif train.status == "copied":
            log.info("train run %s (%s) %s", train.run_id, who, train.reason)
        elif train.status == "skipped":
            log.info("train run %s (%s) already finished; skipped", train.run_id, who)
        elif train.status == "failed":
            failed.append(f"{who}: train run {train.run_id} FAILED")
            continue
        elif train.status == "not_started":  # driven elsewhere, or no usable checkpoint
            failed.append(f"{who}: {train.reason}")
            continue
        tested.append(k)
    if cfg.train.test_after and tested:  # the trained seeds' test laps, driven together
        tests = evaluate_stages(
            [cfgs[k] for k in tested],
            client,
            experiment_id,
            [labels[k] for k in tested],
            [trains[k].run_id for k in tested],
            progress=cfg.progress,
        )
        for k, test in zip(tested, tests, strict=True):
            entry = result["runs"][k]
            entry["test"] = {"run_id": test.run_id, "status": test.status, "summary": test.summary}
            statuses.append(test.status)
            summaries.append(test.summary)
            by_member.append((_member(cfgs[k], cfgs), test.summary))
            log.info("test run %s %s: %s", test.run_id, test.status, json.dumps(test.summary))
            if test.status == "not_started":
                failed.append(f"seed {cfgs[k].seed}: test {test.reason}")
    if failed:
        raise RunFailed("; ".join(failed) + " (see the log above for why)")
    result["point"] = point_result(statuses, summaries)
    if cfg.pool:  # what each configuration of the job did, not their mean
        members = [_member(c, cfgs) for c in cfgs]
        result["point"]["members"] = [
            {"label": m, **point_result(statuses, [s for n, s in by_member if n == m])}
            for m in dict.fromkeys(members)
        ]
    copied = sum(train.status == "copied" for train in trains)
    if copied:  # not a measure of what training such a point takes (the sweep's ETA)
        result["point"]["copied"] = copied
    return result


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _hydra_main(cfg: DictConfig) -> dict:
    return run_job(train_and_test, cfg)


@command("lcbench-train")
def main() -> None:
    with summarized_sweep("lcbench-train"):
        precheck(sys.argv[1:], "config")
        _hydra_main()


if __name__ == "__main__":
    main()
