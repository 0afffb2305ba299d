"""Where the MLflow store is, how to reach it, and calling it safely from parallel jobs.

Every call to the store goes through `retry`, because parallel jobs writing to one SQLite file
meet "database is locked"; only that is retried. What no retry can fix (a read-only store, a
full disk, a user without write permission) is a one-line `TrackingError` at once, and a server
that does not answer is a one-line `TrackingLost`.

A new SQLite store is created whole or not at all: its schema is built in a temporary file
beside it and renamed into place, under a lock on the directory, so concurrent first runs do
not race the schema and a first run killed while creating it leaves no half-made store.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import http.client
import logging
import os
import random
import re
import sqlite3
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import requests
import urllib3
from mlflow.entities import ViewType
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


class StoreRefused(TrackingError):
    """The store answered but refuses what was asked (read-only, full, no permission): retrying
    cannot help. `original` is the error it said it with."""

    def __init__(self, message: str, original: BaseException | None = None) -> None:
        super().__init__(message)
        self.original = original


# What requests/urllib3 say, somewhere in MLflow's message, when a server cannot be reached
# ("Connection broken": it died while sending a response, IncompleteRead).
UNREACHABLE = (
    "Connection refused",
    "Connection reset",
    "Connection aborted",
    "Connection broken",
    "RemoteDisconnected",
    "timed out",
    "Max retries exceeded",
)
# The same by type, for a wording not above: the connection failed or broke off mid-response.
UNREACHABLE_TYPES = (
    ConnectionError,
    TimeoutError,
    http.client.HTTPException,
    requests.exceptions.ConnectionError,
    requests.exceptions.ChunkedEncodingError,
    requests.exceptions.Timeout,
    urllib3.exceptions.ProtocolError,
)
LOCKED = ("database is locked", "database is busy")
# What SQLite, the file system or a server say when a write can never succeed: the reason told.
REFUSED = (
    ("readonly database", "is read-only"),
    ("Read-only file system", "is on a read-only file system"),
    ("database or disk is full", "is full (no space left on its disk)"),
    ("No space left on device", "is full (no space left on its disk)"),
    ("Disk quota exceeded", "is full (disk quota exceeded)"),
    ("File too large", "hit the file size limit"),
    ("error code 403", "refused the request: permission denied"),
    ("PERMISSION_DENIED", "refused the request: permission denied"),
    ("error code 401", "refused the request: not authenticated"),
    ("UNAUTHENTICATED", "refused the request: not authenticated"),
    ("disk I/O error", "had a disk I/O error"),
    ("Permission denied", "refused the request: permission denied"),
)
REFUSED_ERRNOS = {
    errno.EROFS: "is on a read-only file system",
    errno.ENOSPC: "is full (no space left on its disk)",
    errno.EDQUOT: "is full (disk quota exceeded)",
    errno.EFBIG: "hit the file size limit",
    errno.EACCES: "refused the request: permission denied",
    errno.EPERM: "refused the request: permission denied",
}


def _chain(exc: BaseException) -> list[BaseException]:
    seen: list[BaseException] = []
    while exc is not None and exc not in seen and len(seen) < 10:
        seen.append(exc)
        exc = exc.__cause__ or exc.__context__
    return seen


def unreachable_reason(exc: BaseException) -> str | None:
    """A short reason if `exc` says the tracking server could not be reached, else None."""
    chain = _chain(exc)
    text = " ".join(str(e) for e in chain)
    reason = next((needle for needle in UNREACHABLE if needle in text), None)
    if reason is None:
        broken = [e for e in chain if isinstance(e, UNREACHABLE_TYPES)]
        if not broken:
            return None
        reason = type(broken[-1]).__name__
    server = re.search(r"https?://[^/\s]+", text)
    return f"{server.group(0)}: {reason}" if server else reason


def refused_reason(exc: BaseException) -> str | None:
    """What the store refuses, if `exc` says a write (or a read) can never succeed, else None."""
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in REFUSED_ERRNOS:
            where = f": {e.filename}" if e.filename else ""
            return f"{REFUSED_ERRNOS[e.errno]} ({os.strerror(e.errno)}{where})"
    text = " ".join(str(e) for e in _chain(exc))
    for needle, reason in REFUSED:
        if needle in text:
            return f"{reason} ({needle})"
    return None


def resolve_tracking_uri(configured: str | None = None) -> str:
    """`tracking.uri` if given, else MLFLOW_TRACKING_URI, else `sqlite:///<project>/mlflow.db`."""
    if configured:
        return configured
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{PROJECT_DIR / 'mlflow.db'}"


def describe_store(uri: str) -> str:
    """The store as a page that others read names it, without this machine's paths or a
    server's credentials: `sqlite:///mlflow.db (project store)`, another SQLite file by its
    path in the project (or only its name, outside it), a server's URL without user:password."""
    if uri.startswith("sqlite:///"):
        path = Path(uri.removeprefix("sqlite:///").split("?", 1)[0]).resolve()
        project = PROJECT_DIR.resolve()
        if path == project / "mlflow.db":
            return "sqlite:///mlflow.db (project store)"
        if path.is_relative_to(project):
            return f"sqlite:///{path.relative_to(project).as_posix()} (in the project)"
        return f"an SQLite file {path.name} outside the project"
    return re.sub(r"^(\w+://)[^/@]*@", r"\1", uri)


def retry(fn: Callable[..., T], *args: Any, attempts: int = 8, **kwargs: Any) -> T:
    """Call fn, retrying with jittered exponential backoff while SQLite says it is locked
    (MLflow's own 20 s busy timeout comes first). A store that refuses the call for good
    (read-only, full, HTTP 401/403) is a one-line StoreRefused at once; a server that does not
    answer, once MLflow's HTTP retries (MLFLOW_HTTP_REQUEST_MAX_RETRIES, ...) are spent, is a
    one-line TrackingLost."""
    for attempt in range(attempts):
        try:
            return fn(*args, **kwargs)
        except TrackingError:
            raise
        except Exception as exc:  # MlflowException, the SQLAlchemy error under it, an OSError
            locked = any(needle in str(exc) for needle in LOCKED)
            if not locked or attempt == attempts - 1:
                if not locked:
                    refused = refused_reason(exc)
                    if refused is not None:  # one line: the SQL and its traceback stay out
                        raise StoreRefused(f"tracking store {refused}", exc) from None
                    reason = unreachable_reason(exc)
                    if reason is not None:
                        raise TrackingLost(f"tracking server stopped answering ({reason})") from exc
                raise
            pause = min(5.0, 0.1 * 2**attempt) * (0.5 + random.random())
            log.warning(
                "tracking store busy (database is locked); retry %d in %.1f s", attempt + 1, pause
            )
            time.sleep(pause)
    raise AssertionError("unreachable")


def sqlite_path(uri: str) -> Path | None:
    """The database file of a plain `sqlite:///path` URI (None for anything else, including
    SQLite URIs with query options, which are left to MLflow)."""
    if not uri.startswith("sqlite:///") or "?" in uri:
        return None
    path = uri.removeprefix("sqlite:///")
    return Path(path) if path and path != ":memory:" else None


# Any of these in a database means MLflow made (or began to make) it.
MLFLOW_TABLES = {"alembic_version", "experiments", "runs", "metrics"}


def _tables(path: Path) -> set[str]:
    """The tables of an existing SQLite file, opened read-only."""
    con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=30)
    try:
        return {row[0] for row in con.execute("select name from sqlite_master where type='table'")}
    finally:
        con.close()


@contextlib.contextmanager
def _directory_lock(directory: Path) -> Iterator[None]:
    """An exclusive flock on the directory itself (released by the kernel if we are killed)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as exc:  # a file system without flock: the link below still never
            log.debug("no lock on %s (%s)", directory, exc)  # puts a store over another
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _creating_name(path: Path, pid: int) -> Path:
    return path.with_name(f".{path.name}.creating-{pid}")


def pid_alive(pid: int) -> bool:
    """Whether a process of this pid runs here (one we may not signal runs too)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale(path: Path) -> None:
    """The temporary files (and their journals) of creators killed before their rename."""
    for stale in path.parent.glob(f".{path.name}.creating-*"):
        pid = re.match(r".*\.creating-(\d+)", stale.name)
        if pid and not pid_alive(int(pid.group(1))):
            stale.unlink(missing_ok=True)


def _create_sqlite_store(path: Path, uri: str) -> None:
    """Build the schema in a temporary file beside `path` and rename it into place; the
    directory lock makes concurrent first runs take turns (the second finds the store made)."""
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    with _directory_lock(path.parent):
        if path.exists() and path.stat().st_size > 0 and _tables(path):
            return  # another process made it while we waited for the lock
        _remove_stale(path)
        tmp = _creating_name(path, os.getpid())
        tmp.unlink(missing_ok=True)
        tmp.touch()  # a directory that cannot be written fails here, at once
        tmp_uri = f"sqlite:///{tmp}"
        try:
            store = SqlAlchemyStore(tmp_uri, artifact_root(uri))
            store.engine.dispose()
            SqlAlchemyStore._engine_map.pop(tmp_uri, None)  # never used again under this name
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            if path.exists():  # an empty file: nothing in it to lose
                os.replace(tmp, path)
            else:
                try:
                    os.link(tmp, path)  # never over a store another process just made
                except FileExistsError:
                    log.info("another process created %s first", path)
                except OSError:  # no hard links here: the directory lock has to do
                    os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    log.info("created a new tracking store %s", path)


def _probe_write(path: Path) -> None:
    """Write (and roll back) one row of MLflow's schema table: a read-only file or file system
    says so here, before any run is created. A store busy with another writer passes."""
    con = sqlite3.connect(path, timeout=5, isolation_level=None)
    try:
        con.execute("BEGIN IMMEDIATE")
        con.execute("UPDATE alembic_version SET version_num = version_num")
        con.execute("ROLLBACK")
    except sqlite3.OperationalError as exc:
        if not any(needle in str(exc) for needle in LOCKED):
            raise
    finally:
        con.close()


def _prepare_sqlite(path: Path, uri: str) -> None:
    """Make sure `path` is an MLflow store that can be written: create a new one whole, refuse
    a database of something else (MLflow would add its tables to it silently)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tables = _tables(path) if path.exists() and path.stat().st_size > 0 else set()
    if tables:
        with contextlib.suppress(OSError):  # a read-only directory keeps what it has
            _remove_stale(path)
    if not tables:
        _create_sqlite_store(path, uri)
    elif "alembic_version" not in tables and tables & MLFLOW_TABLES:
        raise TrackingError(
            f"tracking store {uri} has an incomplete MLflow schema (no alembic_version: made by"
            " a first run killed while creating it?); move the file away to start a new store"
        )
    elif not tables & MLFLOW_TABLES:
        shown = ", ".join(sorted(tables)[:5]) + (", ..." if len(tables) > 5 else "")
        raise TrackingError(
            f"tracking store {uri} is an SQLite database without MLflow's schema (tables: "
            f"{shown}); refusing to add MLflow's tables to it: point tracking.uri elsewhere"
        )


def _refused_message(uri: str, exc: BaseException) -> str:
    reason = refused_reason(exc)
    if reason is not None:
        return f"tracking store {uri} {reason}"
    return f"tracking store {uri} is not usable: {first_line(exc)}"


def connect(uri: str) -> MlflowClient:
    """A client for the store at `uri`, checked to answer; TrackingError if it does not.

    A new SQLite store is created here (whole: see `_create_sqlite_store`); an existing one is
    checked to be MLflow's (`ensure_experiment` checks that it takes writes)."""
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5) as response:
                response.read()
        except (urllib.error.URLError, OSError, ValueError) as exc:
            reason = getattr(exc, "reason", exc)
            raise TrackingError(f"tracking server {uri} is not reachable: {reason}") from None
    try:
        path = sqlite_path(uri)
        if path is not None:
            _prepare_sqlite(path, uri)
        client = retry(MlflowClient, tracking_uri=uri)  # opening the store can meet a lock too
        retry(client.search_experiments, max_results=1)
    except TrackingError as exc:
        if isinstance(exc, StoreRefused):
            raise TrackingError(_refused_message(uri, exc.original or exc)) from None
        raise
    except Exception as exc:
        raise TrackingError(_refused_message(uri, exc)) from None
    return client


def artifact_root(uri: str) -> str | None:
    """For an embedded SQLite store, artifacts go next to the database file."""
    if uri.startswith("sqlite:///"):
        return (Path(uri.removeprefix("sqlite:///")).resolve().parent / "mlartifacts").as_uri()
    return None


def check_experiment_name(name: str) -> None:
    """An experiment's name becomes a folder of the artifact store: no separators, no '..'."""
    if (
        not isinstance(name, str)
        or not name
        or len(name) > 100
        or "/" in name
        or "\\" in name
        or ".." in name
        or name.startswith(".")
    ):
        raise TrackingError(
            f"experiment name {name!r} cannot be a folder of the artifact store: no path"
            " separators, no '..', at most 100 characters"
        )


def check_writable(uri: str) -> None:
    """For an SQLite store: a one-line TrackingError now if it cannot take writes (read-only
    file or file system), rather than at the first run's first write."""
    path = sqlite_path(uri)
    if path is None or not path.exists():
        return
    try:
        _probe_write(path)
    except Exception as exc:
        raise TrackingError(_refused_message(uri, exc)) from None


def ensure_experiment(client: MlflowClient, name: str, uri: str) -> str:
    """The experiment's id, creating it once; a parallel creator winning the race is fine.
    Called by whoever is about to write into the experiment, so the store is checked to take
    writes first (reading a read-only store, e.g. for a report, needs only `connect`)."""
    check_experiment_name(name)
    check_writable(uri)
    exp = retry(client.get_experiment_by_name, name)
    if exp is not None:
        return exp.experiment_id
    root = artifact_root(uri)
    try:
        location = f"{root}/{name}" if root else None
        return retry(client.create_experiment, name, artifact_location=location)
    except TrackingError:
        raise
    except MlflowException:
        exp = retry(client.get_experiment_by_name, name)
        if exp is None:
            raise
        return exp.experiment_id


def prepare_store(uri: str, experiment: str) -> str:
    """Create the store's schema and the experiment once, before parallel jobs start."""
    return ensure_experiment(connect(uri), experiment, uri)


def search_all(client: MlflowClient, experiment_ids: list[str], filter_string: str) -> list:
    """Every active run the search finds, page by page (MLflow returns at most 1000 a call)."""
    runs, token = [], None
    while True:
        page = retry(
            client.search_runs,
            experiment_ids,
            filter_string=filter_string,
            run_view_type=ViewType.ACTIVE_ONLY,
            max_results=1000,
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs
