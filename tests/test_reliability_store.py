"""The tracking store under conditions that break it: concurrent and killed first runs, a
database that is not MLflow's, a read-only store, a full disk, a user who may only read.

Each ends in one line (exit status 2 from the entry points) within seconds: only "database is
locked" is retried. The read-only and full file systems are real ones, made in a private mount
namespace of the command (`unshare -m`: a read-only bind mount, a tiny tmpfs), which root can
make here and in CI; where it cannot, those tests skip. A timeout guards each; no wall time is
asserted."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import REPO, MlflowServer
from mlflow.tracking import MlflowClient

from lcbench import tracking

PY = sys.executable
MLFLOW_TABLES = {"experiments", "runs", "metrics", "alembic_version", "evaluation_datasets"}


def _tables(db: Path) -> set[str]:
    with sqlite3.connect(db) as con:
        return {r[0] for r in con.execute("select name from sqlite_master where type='table'")}


def _can_mount() -> bool:
    try:
        done = subprocess.run(
            ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
            capture_output=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return done.returncode == 0


needs_mount = pytest.mark.skipif(
    not _can_mount(), reason="needs root's mount in a private namespace (unshare -m)"
)


def _train_cmd(uri: str, out: Path, *extra: str) -> str:
    args = [
        PY,
        "-m",
        "pipelines.train",
        "env=smoke",
        *(extra or ("method=keep_lane", "test.episodes=1")),
        "progress=false",
        f"tracking.uri={uri}",
        f"hydra.run.dir={out}",
    ]
    return " ".join(args)


def _in_namespace(setup: str, command: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`command` after `setup` (mounts), in a mount namespace of their own: nothing of it is
    left on the machine when the command ends, however it ends."""
    return subprocess.run(
        ["unshare", "-m", "sh", "-c", f"set -e; {setup}; cd {REPO}; exec {command}"],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
    )


def _one_line(done: subprocess.CompletedProcess) -> str:
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr[-3000:]
    assert "Traceback" not in done.stdout, done.stdout[-3000:]
    return lines[0]


# --- creation: whole or not at all ---------------------------------------------------------


def test_a_database_without_mlflows_schema_is_refused_and_left_alone(tmp_path):
    db = tmp_path / "notes.db"
    with sqlite3.connect(db) as con:
        con.execute("create table notes (id integer primary key, text)")
        con.execute("insert into notes (text) values ('mine')")
    with pytest.raises(tracking.TrackingError, match="without MLflow's schema \\(tables: notes\\)"):
        tracking.connect(f"sqlite:///{db}")
    assert _tables(db) == {"notes"}


def test_a_half_made_schema_is_refused_in_one_line(tmp_path):
    """What a first run killed inside MLflow's own schema creation left (before lcbench built
    the schema aside): some of MLflow's tables and no alembic_version."""
    db = tmp_path / "mlflow.db"
    with sqlite3.connect(db) as con:
        con.execute("create table experiments (experiment_id integer primary key)")
        con.execute("create table evaluation_datasets (dataset_id text)")
    with pytest.raises(tracking.TrackingError, match="incomplete MLflow schema") as err:
        tracking.connect(f"sqlite:///{db}")
    assert "\n" not in str(err.value)


def test_an_empty_file_becomes_a_whole_store(tmp_path):
    db = tmp_path / "mlflow.db"
    db.touch()  # what `sqlite3 mlflow.db .quit` or a touch leaves
    uri = f"sqlite:///{db}"
    tracking.prepare_store(uri, "e")
    assert MLFLOW_TABLES <= _tables(db)
    assert [p.name for p in tmp_path.iterdir()] == ["mlflow.db"]  # no temp file left


def test_a_store_that_cannot_be_written_is_refused_at_once(tmp_path):
    """SQLite's own read-only mode (mode=ro): reading works, the first write says why, and it is
    not retried."""
    db = tmp_path / "mlflow.db"
    tracking.prepare_store(f"sqlite:///{db}", "e")
    uri = f"sqlite:///file:{db}?mode=ro&uri=true"
    client = tracking.connect(uri)
    calls = []

    def create():
        calls.append(1)
        return client.create_experiment("new")

    with pytest.raises(tracking.StoreRefused, match="^tracking store is read-only") as err:
        tracking.retry(create)
    assert len(calls) == 1 and "\n" not in str(err.value)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_concurrent_first_runs_make_one_schema(tmp_path, spawn):
    db = tmp_path / "fresh" / "mlflow.db"
    code = (
        "import sys; from lcbench import tracking;"
        f" print(tracking.prepare_store('sqlite:///{db}', 'lcbench'))"
    )
    procs = [
        spawn([PY, "-c", code], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for _ in range(4)
    ]
    outs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [e[-2000:] for _, e in outs]
    assert len({o.strip() for o, _ in outs}) == 1  # one experiment, found by all
    assert MLFLOW_TABLES <= _tables(db)
    assert sorted(p.name for p in db.parent.iterdir()) == ["mlflow.db"]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_kill_at_any_moment_of_store_creation_leaves_a_usable_store(tmp_path, spawn):
    """SIGKILL the first run while it creates the schema (about 3 s here), at several moments:
    the store is either not there or whole, and the next command uses it. Both outcomes are
    seen: a kill as soon as the run starts comes before the store is renamed into place (it is
    absent), one once the run has said "made" comes after (it is there)."""
    code = (
        "import sys, time; from lcbench import tracking; print('go', flush=True);"
        " tracking.prepare_store(sys.argv[1], 'lcbench'); print('made', flush=True);"
        " time.sleep(120)"
    )
    outcomes = {}
    for delay in (0.0, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0, "made"):
        db = tmp_path / f"kill-{delay}" / "mlflow.db"
        uri = f"sqlite:///{db}"
        proc = spawn([PY, "-c", code, uri], cwd=REPO, stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "go"
        if delay == "made":
            assert proc.stdout.readline().strip() == "made"
        else:
            time.sleep(delay)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        outcomes[delay] = db.exists()
        if db.exists():  # made before the kill: whole
            assert MLFLOW_TABLES <= _tables(db), delay
        tracking.prepare_store(uri, "lcbench")  # the next command
        assert MLFLOW_TABLES <= _tables(db), delay
        client = MlflowClient(tracking_uri=uri)
        assert client.get_experiment_by_name("lcbench") is not None
        assert sorted(p.name for p in db.parent.iterdir()) == ["mlflow.db"], delay
    assert outcomes[0.0] is False and outcomes["made"] is True, outcomes


# --- one line, exit 2, within seconds --------------------------------------------------------


@pytest.fixture(scope="module")
def made_store(tmp_path_factory):
    """A store with the test run's experiment in it, to be copied or mounted read-only."""
    root = tmp_path_factory.mktemp("made")
    tracking.prepare_store(f"sqlite:///{root / 'mlflow.db'}", "lcbench")
    return root


@needs_mount
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_existing_store_on_a_read_only_file_system(made_store, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    setup = f"mount --bind {made_store} {ro}; mount -o remount,bind,ro {ro}"
    done = _in_namespace(setup, _train_cmd(f"sqlite:///{ro / 'mlflow.db'}", tmp_path / "out"))
    assert done.returncode == 2
    assert _one_line(done) == (
        f"lcbench-train: error: tracking store sqlite:///{ro / 'mlflow.db'} is read-only"
        " (readonly database)"
    )


@needs_mount
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_new_store_in_a_read_only_directory(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    setup = f"mount --bind {ro} {ro}; mount -o remount,bind,ro {ro}"
    done = _in_namespace(setup, _train_cmd(f"sqlite:///{ro / 'mlflow.db'}", tmp_path / "out"))
    assert done.returncode == 2
    line = _one_line(done)
    assert line.startswith(f"lcbench-train: error: tracking store sqlite:///{ro / 'mlflow.db'}")
    assert "is on a read-only file system (Read-only file system" in line
    assert list(ro.iterdir()) == []


@needs_mount
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_full_disk(made_store, tmp_path):
    """A tmpfs a little larger than the store: the training run's writes fill it."""
    full = tmp_path / "full"
    full.mkdir()
    size_kb = (made_store / "mlflow.db").stat().st_size // 1024 + 64
    setup = f"mount -t tmpfs -o size={size_kb}k tmpfs {full}; cp {made_store}/mlflow.db {full}/"
    train = ("method=dqn", "agent=dqn_fast", "train.episodes=6", "train.checkpoint_every=1")
    cmd = _train_cmd(f"sqlite:///{full / 'mlflow.db'}", tmp_path / "out", *train)
    done = _in_namespace(setup, cmd)
    assert done.returncode == 2
    line = _one_line(done)
    assert line.startswith("lcbench-train: error:") and "is full (" in line, line


class AuthServer(MlflowServer):
    """`mlflow server --app-name basic-auth`: new users may only read (default_permission)."""

    ADMIN = ("admin", "admin-password-for-tests-0")

    def start(self, timeout: float = 120) -> str:
        ini = self.root / "auth.ini"
        ini.write_text(
            "[mlflow]\ndefault_permission = READ\n"
            f"database_uri = sqlite:///{self.root / 'auth.db'}\n"
            f"admin_username = {self.ADMIN[0]}\nadmin_password = {self.ADMIN[1]}\n"
            "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n"
        )
        env = {
            **os.environ,
            "MLFLOW_AUTH_CONFIG_PATH": str(ini),
            "MLFLOW_FLASK_SERVER_SECRET_KEY": "tests-only-secret",
            "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
        }
        env.pop("PYTEST_CURRENT_TEST", None)
        cmd = [
            str(Path(PY).with_name("mlflow")),
            "server",
            "--app-name",
            "basic-auth",
            "--backend-store-uri",
            f"sqlite:///{self.db}",
            "--artifacts-destination",
            str(self.artifacts),
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            "1",
        ]
        log = (self.root / "server.log").open("ab")
        self.proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        deadline = time.monotonic() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"{self.url}/health", timeout=2):
                    return self.url
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.stop()
                    raise RuntimeError(f"auth server did not come up; see {log.name}") from None
                time.sleep(0.5)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_user_who_may_only_read(tmp_path, monkeypatch, run_pipeline):
    pytest.importorskip("flask_wtf")  # mlflow[auth]: the dev extra installs it
    from mlflow.server import get_app_client

    server = AuthServer(tmp_path)
    server.start()
    try:
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", AuthServer.ADMIN[0])
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", AuthServer.ADMIN[1])
        MlflowClient(tracking_uri=server.url).create_experiment("lcbench")
        get_app_client("basic-auth", tracking_uri=server.url).create_user(
            "reader", "reader-password-for-tests-0"
        )
        env = {
            "MLFLOW_TRACKING_USERNAME": "reader",
            "MLFLOW_TRACKING_PASSWORD": "reader-password-for-tests-0",
        }
        done = run_pipeline(
            "pipelines.train",
            "method=keep_lane",
            "env=smoke",
            "test.episodes=1",
            "progress=false",
            f"tracking.uri={server.url}",
            f"hydra.run.dir={tmp_path / 'out'}",
            env=env,
            timeout=240,
        )
    finally:
        server.stop()
    assert done.returncode == 2
    line = _one_line(done)
    assert line.startswith("lcbench-train: error: tracking store refused the request: permission")
    assert "403" in line
