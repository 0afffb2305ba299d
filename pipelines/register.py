"""`python -m pipelines.register run_id=<id>` (`make register RUN=<id>`): a train run's policy
into MLflow's model registry.

    python -m pipelines.register run_id=<train run id> [model_name=lcbench-rule-dqn]
        [tracking_uri=http://127.0.0.1:5000]

The run's MLflow Model (`runs:/<id>/policy`) becomes a new version of `model_name`, tagged with
the run's identity and the summaries of its newest FINISHED test run, and described by them in
one line (lcbench.stages.register). Bad input (no run_id, a run that is not a FINISHED train run
or has no FINISHED test run, a store that does not exist or answer) is one line on stderr and
exit status 2 before anything is written.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from omegaconf import OmegaConf

from lcbench import tracking
from lcbench.config import check_name
from lcbench.errors import ConfigError
from lcbench.stages.register import register_policy
from pipelines._common import BadInput, command, compose_config, fail, precheck
from pipelines.schema import RegisterConfig

RUN_ID = re.compile(r"[0-9a-f]{32}")


def typed(cfg) -> RegisterConfig:
    """The command's config, checked: a run id of 32 hex digits, a model name lcbench accepts."""
    register_cfg: RegisterConfig = OmegaConf.to_object(cfg)
    if not isinstance(register_cfg.run_id, str) or not RUN_ID.fullmatch(register_cfg.run_id):
        raise BadInput(
            f"run_id: expected a train run's id (32 hex digits), got {register_cfg.run_id!r}"
        )
    check_name("model_name", register_cfg.model_name)
    return register_cfg


def run(cfg: RegisterConfig, out=print) -> None:
    uri = tracking.resolve_tracking_uri(cfg.tracking_uri)
    if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).exists():
        raise tracking.TrackingError(f"no MLflow store at {uri.removeprefix('sqlite:///')}")
    client = tracking.connect(uri)
    done = register_policy(client, cfg.run_id, cfg.model_name)
    version = done.version
    if done.logged_model:
        out(f"run {cfg.run_id} had no MLflow Model: logged it from its state dict")
    state = "registered as" if done.new else "already registered as"
    out(f"{state} models:/{version.name}/{version.version} (logged model {done.model_id})")
    out(version.description)


@command("lcbench-register")
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return
    options = [a for a in argv if a.startswith("-")]
    if options:
        fail(BadInput(f"{options[0]}: takes key=value overrides only (run_id=, model_name=, ...)"))
    precheck(argv, "register_schema", typed)
    try:
        run(
            typed(compose_config("register_schema", argv)), out=lambda text: print(text, flush=True)
        )
    except (tracking.TrackingError, ConfigError, BadInput) as exc:
        fail(exc)


if __name__ == "__main__":
    main()
