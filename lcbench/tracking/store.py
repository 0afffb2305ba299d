"""Where the MLflow store is, how to reach it, and calling it safely from parallel jobs.

Every call to the store goes through `retry`, because parallel jobs writing to one SQLite file
meet "database is locked"; a server that does not answer is a one-line `TrackingLost`.
"""

from __future__ import annotations

import logging
import os
import random
import re
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from lcbench.errors import first_line

T = TypeVar("T")
log = logging.getLogger(__name__)

PROJECT_DIR = Path(__file__).resolve().parents[2]


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message is one line."""


class TrackingLost(TrackingError):
    """The tracking server stopped answering after the run had started talking to it."""


# What requests/urllib3 say, somewhere in MLflow's message, when a server cannot be reached.
UNREACHABLE = (
    "Connection refused",
    "Connection reset",
    "Connection aborted",
    "RemoteDisconnected",
    "timed out",
    "Max retries exceeded",
)


def unreachable_reason(exc: BaseException) -> str | None:
    """A short reason if `exc` says the tracking server could not be reached, else None."""
    text = " ".join(str(e) for e in (exc, exc.__cause__, exc.__context__) if e is not None)
    reason = next((needle for needle in UNREACHABLE if needle in text), None)
    if reason is None:
        return None
    server = re.search(r"https?://[^/\s]+", text)
    return f"{server.group(0)}: {reason}" if server else reason


def resolve_tracking_uri(configured: str | None = None) -> str:
    """`tracking.uri` if given, else MLFLOW_TRACKING_URI, else `sqlite:///<project>/mlflow.db`."""
    if configured:
        return configured
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{PROJECT_DIR / 'mlflow.db'}"


def retry(fn: Callable[..., T], *args: Any, attempts: int = 8, **kwargs: Any) -> T:
    """Call fn, retrying with jittered exponential backoff while SQLite says it is locked
    (MLflow's own 20 s busy timeout comes first). A server that does not answer, once MLflow's
    HTTP retries (MLFLOW_HTTP_REQUEST_MAX_RETRIES, ...) are spent, is a one-line TrackingLost."""
    for attempt in range(attempts):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # MlflowException or the SQLAlchemy error under it
            locked = "database is locked" in str(exc) or "database is busy" in str(exc)
            if not locked or attempt == attempts - 1:
                reason = None if locked else unreachable_reason(exc)
                if reason is not None:
                    raise TrackingLost(f"tracking server stopped answering ({reason})") from exc
                raise
            pause = min(5.0, 0.1 * 2**attempt) * (0.5 + random.random())
            log.warning(
                "tracking store busy (database is locked); retry %d in %.1f s", attempt + 1, pause
            )
            time.sleep(pause)
    raise AssertionError("unreachable")


def connect(uri: str) -> MlflowClient:
    """A client for the store at `uri`, checked to answer; TrackingError if it does not."""
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5) as response:
                response.read()
        except (urllib.error.URLError, OSError, ValueError) as exc:
            reason = getattr(exc, "reason", exc)
            raise TrackingError(f"tracking server {uri} is not reachable: {reason}") from None
    try:
        if uri.startswith("sqlite:///"):
            Path(uri.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        client = retry(MlflowClient, tracking_uri=uri)  # opening the store can meet a lock too
        retry(client.search_experiments, max_results=1)
    except Exception as exc:
        raise TrackingError(f"tracking store {uri} is not usable: {first_line(exc)}") from None
    return client


def artifact_root(uri: str) -> str | None:
    """For an embedded SQLite store, artifacts go next to the database file."""
    if uri.startswith("sqlite:///"):
        return (Path(uri.removeprefix("sqlite:///")).resolve().parent / "mlartifacts").as_uri()
    return None


def ensure_experiment(client: MlflowClient, name: str, uri: str) -> str:
    """The experiment's id, creating it once; a parallel creator winning the race is fine."""
    exp = retry(client.get_experiment_by_name, name)
    if exp is not None:
        return exp.experiment_id
    root = artifact_root(uri)
    try:
        location = f"{root}/{name}" if root else None
        return retry(client.create_experiment, name, artifact_location=location)
    except MlflowException:
        exp = retry(client.get_experiment_by_name, name)
        if exp is None:
            raise
        return exp.experiment_id


def prepare_store(uri: str, experiment: str) -> str:
    """Create the store's schema and the experiment once, before parallel jobs start."""
    return ensure_experiment(connect(uri), experiment, uri)
