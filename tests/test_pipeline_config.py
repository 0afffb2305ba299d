"""The Hydra config tree composes for every group option, and bad input fails in one line."""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf.errors import ConfigAttributeError, ValidationError

from lcbench.config import ConfigError
from lcbench.env import EnvConfig
from pipelines._common import CONF_DIR, to_config

REPO = Path(__file__).resolve().parents[1]
# conf/hydra/launcher/*.yaml share their names with the launcher plugins' schemas, on purpose
pytestmark = pytest.mark.filterwarnings("ignore:(?s).*is validated against ConfigStore schema")


def _compose(*overrides: str) -> dict:
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return dataclasses.asdict(to_config(compose("config", overrides=list(overrides))))


@pytest.mark.parametrize(
    "method,rules",
    [
        ("dqn", False),
        ("rule_dqn", True),
        ("rules_only", True),
        ("keep_lane", False),
        ("mobil", False),
    ],
)
def test_methods_set_the_rule_filter(method, rules):
    cfg = _compose(f"method={method}")
    assert cfg["method"]["name"] == method
    assert cfg["env"]["rules"]["enabled"] is rules


@pytest.mark.parametrize(
    "reward",
    [
        "paper",
        "original_code",
        "chain_collision",
        "no_lane_change_cost",
        "speed_only",
        "heavy_collision",
    ],
)
def test_reward_group_sets_the_env_reward(reward):
    assert _compose(f"reward={reward}")["env"]["reward"] == reward


def test_env_keys_are_the_contract_names():
    for env in ("udacity", "smoke", "dense", "sparse"):
        cfg = _compose(f"env={env}")
        assert set(cfg["env"]) == {f.name for f in dataclasses.fields(EnvConfig)}, env
    assert _compose("env=smoke")["env"]["lap_length_m"] == 300.0


def test_paper_defaults():
    cfg = _compose()
    agent = cfg["agent"]
    assert (agent["lr"], agent["gamma"], agent["batch_size"]) == (0.00025, 0.9, 16)
    assert agent["two_memories"] and agent["memory_size"] == 20_000
    assert agent["target_update_every"] == 10
    assert agent["epsilon"]["schedule"] == "report"
    assert (cfg["train"]["episodes"], cfg["test"]["episodes"]) == (100, 10)
    assert cfg["env"]["lap_length_m"] == 6946.0


def test_experiments_compose_with_their_sweeps():
    for name in (
        "paper_table",
        "reward_ablation",
        "smoke",
        "calibration",
        "claims",
        "claims_code",
        "one_at_a_time",
        "smoke_claims",
        "smoke_calibration",
        "transfer",
        "smoke_transfer",
        "precision",
    ):
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", overrides=[f"experiment={name}"], return_hydra_config=True)
        assert cfg.experiment_name == name
        assert "method" in cfg.hydra.sweeper.params
    smoke = _compose("experiment=smoke")
    assert smoke["env"]["lap_length_m"] == 300.0 and smoke["train"]["episodes"] == 2


@pytest.mark.parametrize(
    "override,error,message,cause,cause_message",
    [
        ("method=nope", MissingConfigException, "Could not find 'method/nope'", None, None),
        ("reward=nope", MissingConfigException, "Could not find 'reward/nope'", None, None),
        (
            "agent.lrr=1",
            ConfigCompositionException,
            "Could not override 'agent.lrr'",
            ConfigAttributeError,
            "Key 'lrr' not in 'AgentConfig'",
        ),
        (
            "agent.lr=abc",
            ConfigCompositionException,
            "Error merging override agent.lr=abc",
            ValidationError,
            "Value 'abc' of type 'str' could not be converted to Float",
        ),
        ("agent.lr=0", ConfigError, "agent.lr=0.0: must be in (0, 1]", None, None),
        ("train.episodes=0", ConfigError, "train.episodes=0: must be in [1, 100000]", None, None),
        ("env.reward=nope", ConfigError, "env.reward='nope': expected one of paper", None, None),
        ("env.lanes_count=4", ConfigError, "env.lanes_count=4: only 3 is supported", None, None),
        (
            "agent.epsilon.staged_floors=[[inf,0.3]]",
            ConfigError,
            "agent.epsilon.staged_floors=[inf, 0.3]: expected [until episode in 0 .. 100000",
            None,
            None,
        ),
        (
            "agent.epsilon.staged_decays=[[1e400,0.9]]",
            ConfigError,
            "agent.epsilon.staged_decays=[inf, 0.9]",
            None,
            None,
        ),
        (
            "env.traffic_sees_ego=false",
            None,
            None,
            None,
            None,
        ),
    ],
)
def test_bad_values_fail_at_composition(override, error, message, cause, cause_message):
    """Each bad value fails with its own exception type and the message naming the key (the
    schema's, Hydra's or lcbench's own check), not just any config error."""
    if error is None:  # a good value beside them: composes
        _compose(override)
        return
    with pytest.raises(error, match=re.escape(message)) as info:
        _compose(override)
    assert type(info.value) is error, repr(info.value)  # not a subclass standing in for it
    if cause is not None:
        assert type(info.value.__cause__) is cause, repr(info.value.__cause__)
        assert cause_message in str(info.value.__cause__)


def _cli(*args: str, env: dict | None = None, timeout: float = 120):
    return subprocess.run(
        [sys.executable, "-m", "pipelines.train", *args],
        cwd=REPO,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow  # a process per case
@pytest.mark.parametrize(
    "args,needle",
    [
        (["method=nope"], "Could not find 'method/nope'"),
        (["reward=nope"], "Could not find 'reward/nope'"),
        (["train.episodes=-1"], "train.episodes=-1: must be in [1, 100000]"),
        (["agent.lr=0"], "agent.lr=0.0: must be in (0, 1]"),
        (["agent.lrr=1"], "Key 'lrr' not in 'AgentConfig'"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_status_2(args, needle, tmp_path):
    db = tmp_path / "mlflow.db"
    proc = _cli(*args, f"tracking.uri=sqlite:///{db}", f"hydra.run.dir={tmp_path}")
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert not db.exists()  # failed before touching the store, let alone simulating


@pytest.mark.slow
def test_cli_unreachable_tracking_server(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = _cli("env=smoke", f"tracking.uri=http://127.0.0.1:{port}", f"hydra.run.dir={tmp_path}")
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "is not reachable" in lines[0], proc.stderr


@pytest.mark.slow
def test_evaluate_without_a_train_run_fails_cleanly(tmp_path):
    db = tmp_path / "mlflow.db"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipelines.evaluate",
            "method=rule_dqn",
            "env=smoke",
            f"tracking.uri=sqlite:///{db}",
            f"hydra.run.dir={tmp_path}",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "no finished train run" in lines[0], proc.stderr
    with sqlite3.connect(db) as con:  # the store exists now, but holds no run
        assert con.execute("select count(*) from runs").fetchone()[0] == 0
