"""End to end: a smoke policy trained by the train pipeline, registered by the one command, and
served by a real `mlflow models serve --env-manager local` on 127.0.0.1 answers real
observations over HTTP with the actions of the in-process greedy policy.

Its observations come from laps under random actions, every 4th decision of 1500 m laps, so
that the served actions vary (same seeds, same batch every run)."""

from __future__ import annotations

import json
import os
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from conftest import free_port
from mlflow.tracking import MlflowClient
from test_policy_model import _finished_train_run, observations, one_by_one

from lcbench import tracking
from lcbench.agents.policies import greedy_policy
from lcbench.names import POLICY_MODEL, REGISTERED_MODEL
from lcbench.stages import load_greedy_policy
from lcbench.stages.policy_model import find_policy_model
from lcbench.stages.register import register_policy

pytestmark = pytest.mark.slow
VENV_BIN = Path(sys.executable).parent


def _post(url: str, body: dict) -> tuple[int, dict]:
    request = urllib.request.Request(
        url, json.dumps(body).encode(), {"Content-Type": "application/json"}
    )
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _wait_up(url: str, proc, log: Path, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(f"{url}/ping", timeout=2):
                return
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    f"mlflow models serve did not come up:\n{log.read_text()}"
                ) from None
            time.sleep(0.5)


@pytest.mark.timeout(900)
def test_a_served_policy_answers_as_the_in_process_one(run_pipeline, spawn, tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = {"MLFLOW_TRACKING_URI": uri}
    train = run_pipeline(
        "pipelines.train",
        "method=rule_dqn",
        "env=smoke",
        "agent=dqn_fast",
        "agent.network=keras_as_run",  # a smoke policy of the paper network keeps one action
        "train.episodes=2",
        "train.checkpoint_every=1",
        "test.episodes=1",
        "progress=false",
        f"hydra.run.dir={tmp_path / 'run'}",
        env=env,
    )
    assert train.returncode == 0, train.stderr[-3000:]
    client = MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs(
        [client.get_experiment_by_name("lcbench").experiment_id],
        "tags.`lcbench.stage` = 'train'",
    )
    run_id = run.info.run_id

    registered = run_pipeline("pipelines.register", f"run_id={run_id}", env=env)
    assert registered.returncode == 0, registered.stderr[-3000:]
    assert f"registered as models:/{REGISTERED_MODEL}/1" in registered.stdout
    unknown = run_pipeline("pipelines.register", f"run_id={'0' * 32}", env=env)
    lines = [line for line in unknown.stderr.splitlines() if line.strip()]
    assert unknown.returncode == 2 and len(lines) == 1 and "no such run" in lines[0], lines

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log = tmp_path / "serve.log"
    serve_env = {
        **os.environ,
        **env,
        "PATH": f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}",  # uvicorn, as make does
    }
    with log.open("wb") as out:
        proc = spawn(
            [
                str(VENV_BIN / "mlflow"),
                "models",
                "serve",
                "-m",
                f"runs:/{run_id}/{POLICY_MODEL}",
                "--env-manager",
                "local",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
            ],
            env=serve_env,
            stdout=out,
            stderr=out,
        )
    _wait_up(url, proc, log)

    batch = observations(every=4, lap_m=1500.0)
    body = {"inputs": {key: value.tolist() for key, value in batch.items()}}
    status, answer = _post(f"{url}/invocations", body)
    assert status == 200, answer
    expected = one_by_one(load_greedy_policy(run_id, uri), batch)
    assert answer["predictions"] == expected and len(set(expected)) == 3  # row by row
    # the signature is enforced: a grid of the wrong shape is refused, not guessed at
    status, answer = _post(f"{url}/invocations", {"inputs": {"grid": [[1.0]], "ego": [[0.0] * 3]}})
    assert status == 400 and "shape" in answer["message"]


def test_the_policy_is_logged_loaded_and_registered_through_a_tracking_server(mlflow_server):
    """The same on `mlflow server` (artifacts proxied): an older run's model logged by the
    registration, then loaded by the test stage's loader."""
    uri = mlflow_server.url
    client = tracking.connect(uri)
    exp_id = tracking.ensure_experiment(client, "policy-server", uri)
    run_id = _finished_train_run(client, exp_id, tested=True)
    done = register_policy(client, run_id)
    assert done.new and done.logged_model
    assert done.version.source.startswith("mlflow-artifacts:")
    assert find_policy_model(client, run_id).model_id == done.model_id
    batch = observations(8)
    state = tracking.load_q_network(client, run_id)
    assert one_by_one(load_greedy_policy(run_id, uri), batch) == one_by_one(
        greedy_policy(state), batch
    )
