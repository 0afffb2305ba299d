"""`python -m pipelines.train`: train a method (and, by default, test it) into MLflow.

    python -m pipelines.train method=rule_dqn seed=3
    python -m pipelines.train --multirun experiment=paper_table

Non-learning methods (rules_only, keep_lane, mobil) have no training; for them this runs the
test stage only.
"""

from __future__ import annotations

import json
import logging
import sys

import hydra
from omegaconf import DictConfig

from lcbench.config import Config, per_seed
from lcbench.stages import evaluate_stages
from lcbench.stages.train import train_stages
from lcbench.tracking import run_labels
from pipelines._common import (
    CONF_DIR,
    RunFailed,
    command,
    open_store,
    precheck,
    run_job,
    summarized_sweep,
)
from pipelines._sweep import point_result

log = logging.getLogger("lcbench")


def train_and_test(cfg: Config, choices: dict) -> dict:
    """Train the job's seeds together (each its own run), then test the trained ones together."""
    client, experiment_id, uri = open_store(cfg)
    cfgs = per_seed(cfg)
    labels = [run_labels(c, env_name=choices.get("env") or "custom") for c in cfgs]
    trains = train_stages(cfgs, client, experiment_id, labels, progress=cfg.progress)
    result = {"tracking_uri": uri, "runs": []}
    failed, statuses, summaries, tested = [], [], [], []
    for k, (c, train) in enumerate(zip(cfgs, trains, strict=True)):
        entry = {"seed": c.seed, "train": {"run_id": train.run_id, "status": train.status}}
        result["runs"].append(entry)
        statuses.append(train.status)
        if train.status == "finished":
            log.info("train run %s (seed %d) finished: %s", train.run_id, c.seed, train.timing)
        elif train.status == "copied":
            log.info("train run %s (seed %d) %s", train.run_id, c.seed, train.reason)
        elif train.status == "skipped":
            log.info("train run %s (seed %d) already finished; skipped", train.run_id, c.seed)
        elif train.status == "failed":
            failed.append(f"seed {c.seed}: train run {train.run_id} FAILED")
            continue
        elif train.status == "not_started":  # driven elsewhere, or no usable checkpoint
            failed.append(f"seed {c.seed}: {train.reason}")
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
            log.info("test run %s %s: %s", test.run_id, test.status, json.dumps(test.summary))
            if test.status == "not_started":
                failed.append(f"seed {cfgs[k].seed}: test {test.reason}")
    if failed:
        raise RunFailed("; ".join(failed) + " (see the log above for why)")
    result["point"] = point_result(statuses, summaries)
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
