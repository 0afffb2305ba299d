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

from lcbench.config import Config
from lcbench.stages import evaluate_stage, train_stage
from lcbench.tracking import run_labels
from pipelines._common import CONF_DIR, open_store, precheck, run_job, summarized_sweep

log = logging.getLogger("lcbench")


def train_and_test(cfg: Config, choices: dict) -> dict:
    client, experiment_id, uri = open_store(cfg)
    labels = _labels(cfg, choices)
    result = {"tracking_uri": uri}
    train = train_stage(cfg, client, experiment_id, labels, progress=cfg.progress)
    result["train"] = {"run_id": train.run_id, "status": train.status, "timing": train.timing}
    if train.status == "finished":
        log.info("train run %s finished: %s", train.run_id, json.dumps(train.timing))
    elif train.status == "skipped":
        log.info("train run %s already finished; skipped", train.run_id)
    if cfg.train.test_after:
        test = evaluate_stage(
            cfg, client, experiment_id, labels, train_run_id=train.run_id, progress=cfg.progress
        )
        result["test"] = {"run_id": test.run_id, "status": test.status, "summary": test.summary}
        log.info("test run %s %s: %s", test.run_id, test.status, json.dumps(test.summary))
    return result


def _labels(cfg: Config, choices: dict) -> dict:
    return run_labels(cfg, env_name=choices.get("env") or "custom")


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _hydra_main(cfg: DictConfig) -> dict:
    return run_job(train_and_test, cfg)


def main() -> None:
    precheck(sys.argv[1:], "config")
    with summarized_sweep("lcbench-train"):
        _hydra_main()


if __name__ == "__main__":
    main()
