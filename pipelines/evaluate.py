"""`python -m pipelines.evaluate`: the test stage alone, on an existing train run.

    python -m pipelines.evaluate method=rule_dqn seed=3 test.episodes=10

The train run is the finished one with the same config (or `test.train_run_id=<id>`); a
non-learning method needs none.
"""

from __future__ import annotations

import json
import logging
import sys

import hydra
from omegaconf import DictConfig

from lcbench.config import Config, per_seed
from lcbench.names import LEARNING_METHODS
from lcbench.stages import evaluate_stages, find_finished_train_run
from lcbench.tracking import run_labels
from pipelines._common import (
    CONF_DIR,
    BadInput,
    RunFailed,
    command,
    open_store,
    precheck,
    run_job,
    summarized_sweep,
)
from pipelines._sweep import point_result

log = logging.getLogger("lcbench")


def evaluate(cfg: Config, choices: dict) -> dict:
    """The test stage of the job's seeds (their laps together), on the train runs found by their
    hash."""
    client, experiment_id, uri = open_store(cfg)
    cfgs = per_seed(cfg)
    train_run_ids = []
    for c in cfgs:  # every train run is found before any test runs
        train_run_id = c.test.train_run_id
        if train_run_id is None and c.method.name in LEARNING_METHODS:
            run = find_finished_train_run(client, experiment_id, c)
            if run is None:
                raise BadInput(
                    f"no finished train run of method={c.method.name} seed={c.seed} with this"
                    f" config in {uri}; run pipelines.train first or set test.train_run_id"
                )
            train_run_id = run.info.run_id
        train_run_ids.append(train_run_id)
    labels = [run_labels(c, env_name=choices.get("env") or "custom") for c in cfgs]
    results = evaluate_stages(
        cfgs, client, experiment_id, labels, train_run_ids, progress=cfg.progress
    )
    tests, busy = [], []
    for c, test in zip(cfgs, results, strict=True):
        log.info("test run %s %s: %s", test.run_id, test.status, json.dumps(test.summary))
        tests.append(
            {"seed": c.seed, "run_id": test.run_id, "status": test.status, "summary": test.summary}
        )
        if test.status == "not_started":  # the same test run driven by another process
            busy.append(f"seed {c.seed}: test {test.reason}")
    if busy:
        raise RunFailed("; ".join(busy))
    point = point_result([t["status"] for t in tests], [t["summary"] for t in tests])
    return {"tracking_uri": uri, "tests": tests, "point": point}


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _hydra_main(cfg: DictConfig) -> dict:
    return run_job(evaluate, cfg)


@command("lcbench-evaluate")
def main() -> None:
    with summarized_sweep("lcbench-evaluate"):
        precheck(sys.argv[1:], "config")
        _hydra_main()


if __name__ == "__main__":
    main()
