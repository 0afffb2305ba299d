"""Shared fixtures: a real `mlflow server` that a test can kill and restart, and a way to run
the pipelines as the user does (a subprocess from the repository root)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Short MLflow HTTP retries, so a dead server is noticed in seconds rather than minutes.
SHORT_HTTP_RETRIES = {
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "1",
    "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "10",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MlflowServer:
    """`mlflow server` on 127.0.0.1 with a SQLite backend and served artifacts under `root`.

    It runs in its own process group (mlflow starts uvicorn and a job runner as children), so
    `kill` takes the whole server down at once, like a crashed host, and `start` brings it back
    on the same port with the same stores."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.db = root / "server.db"
        self.artifacts = root / "served"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 120) -> str:
        cmd = [
            str(Path(sys.executable).with_name("mlflow")),
            "server",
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
        env = {k: v for k, v in os.environ.items() if k != "PYTEST_CURRENT_TEST"}
        env["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] = "false"  # no job-runner process needed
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
                    raise RuntimeError(f"mlflow server did not come up; see {log.name}") from None
                time.sleep(0.5)

    def _signal_group(self, sig: int) -> None:
        if self.proc is None:
            return
        if sig != signal.SIGKILL and self.proc.poll() is not None:
            return  # a polite signal only while the parent lives; SIGKILL also reaps children
        try:
            os.killpg(self.proc.pid, sig)  # the group this server's start() created
        except ProcessLookupError:
            pass

    def kill(self) -> None:
        """SIGKILL the server and its workers, mid-request if need be."""
        self._signal_group(signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait(timeout=30)
        self._wait_port_free()

    def stop(self) -> None:
        if self.proc is None:
            return
        self._signal_group(signal.SIGTERM)
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self._signal_group(signal.SIGKILL)
            self.proc.wait(timeout=30)
        self._signal_group(signal.SIGKILL)  # children that outlived their parent
        self.proc = None

    def _wait_port_free(self, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) != 0:
                    return
            time.sleep(0.2)


@pytest.fixture
def one_thread():
    """One torch thread, as a run sets it (threads=1): a batched matrix product then splits
    alike for any K, so the bitwise tests of the learner compare like with like."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """The stages set torch's thread count for the whole process (configure_process); put it
    back after each test, so that no test runs with another's setting (float reductions, and
    so golden digests, depend on it) and the outcome does not depend on the tests' order."""
    import torch

    threads = torch.get_num_threads()
    yield
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """A started MlflowServer (see the class), shared by a module's tests (a server takes a
    while to start on a busy machine): give each test its own experiment. Stopped, with its
    children, after the module."""
    server = MlflowServer(tmp_path_factory.mktemp("server"))
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def spawn():
    """`spawn(cmd, **popen_kwargs)`: a subprocess.Popen in its own process group, killed with
    its children at teardown if it still runs, so a test stopped by its timeout (or a failed
    assertion) leaves no sweep or training run behind."""
    procs: list[subprocess.Popen] = []

    def start(cmd: list[str], **kwargs) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, start_new_session=True, **kwargs)
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=30)


@pytest.fixture
def run_pipeline():
    """`run_pipeline("pipelines.train", *args, env={...})`: the CompletedProcess of a
    pipeline run from the repository root, with text output."""

    def run(module: str, *args: str, env: dict | None = None, timeout: float = 600):
        return subprocess.run(
            [sys.executable, "-m", module, *args],
            cwd=REPO,
            env={**os.environ, "SDL_VIDEODRIVER": "dummy", "MPLBACKEND": "Agg", **(env or {})},
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    return run
