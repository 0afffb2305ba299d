"""Who drives a run: a lease kept in two run tags, so that two processes never drive one run.

MLflow has no compare-and-set, so a lease is claimed in steps that settle every race the same
way for every contender (docs/scale-out.md, "Who drives a run"):

- An owner is `host:pid:start` (`lcbench.owner`, the process's start time in clock ticks, so a
  reused pid is not mistaken for it) with a heartbeat (`lcbench.heartbeat`, unix seconds) that
  a daemon thread refreshes every `LCBENCH_LEASE_HEARTBEAT_S` (30 s) while the run is driven.
- An owner on this host is alive while its process is (a `kill -9` frees its runs at once); an
  owner on another host while its heartbeat is younger than `LCBENCH_LEASE_STALE_S` (120 s).
- An existing run (a resume) is claimed by writing our owner tag, waiting
  `LCBENCH_LEASE_SETTLE_S` (2 s) and reading it back: the last writer wins, the others see its
  tag and back off. A run whose owner is alive is not claimed at all.
- A new run is created with our owner tag; after the same wait, the earliest (start time, then
  run id) of the identity's RUNNING runs with a live owner wins, and every other creator
  deletes its own run. A FINISHED run of the identity that showed up meanwhile wins over all
  of them (a short run can be created and finished by a rival within the wait).
- The owner checks the tag again before each checkpoint and at each heartbeat: a run taken over
  (a heartbeat that stalled for longer than the timeout) is given up without another write.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from pathlib import Path

from mlflow.entities import RunTag
from mlflow.tracking import MlflowClient

from lcbench.names import TAG_PREFIX
from lcbench.tracking.store import TrackingError, pid_alive, retry

log = logging.getLogger(__name__)

OWNER_TAG = f"{TAG_PREFIX}owner"
HEARTBEAT_TAG = f"{TAG_PREFIX}heartbeat"
RESTARTED_BY_TAG = f"{TAG_PREFIX}restarted_by"


def _seconds(name: str, default: float) -> float:
    try:
        return max(0.0, float(os.environ.get(name, default)))
    except ValueError:
        return default


def heartbeat_every() -> float:
    return _seconds("LCBENCH_LEASE_HEARTBEAT_S", 30.0)


def stale_after() -> float:
    return _seconds("LCBENCH_LEASE_STALE_S", 120.0)


def settle() -> float:
    return _seconds("LCBENCH_LEASE_SETTLE_S", 2.0)


class LeaseLost(TrackingError):
    """Another process took the run over; this one stops driving it without another write."""


def _proc() -> bool:
    return Path("/proc/self/stat").exists()


def _start_ticks(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux), None if it does not run."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]  # field 22, counted after "pid (comm)"


def me() -> str:
    """This process as an owner: host:pid:start."""
    pid = os.getpid()
    return f"{socket.gethostname()}:{pid}:{_start_ticks(pid) or 0}"


def owner_tags() -> dict[str, str]:
    return {OWNER_TAG: me(), HEARTBEAT_TAG: str(int(time.time()))}


def alive(owner: str | None, heartbeat: str | None) -> bool:
    """Whether `owner` still drives its run (see the module's docstring)."""
    if not owner:
        return False
    if owner == me():
        return True
    try:
        host, pid_text, start = owner.rsplit(":", 2)
        pid = int(pid_text)
    except ValueError:
        return False
    if host == socket.gethostname():
        if _proc():
            return _start_ticks(pid) == start
        return pid_alive(pid)
    try:
        beat = float(heartbeat or "")
    except ValueError:
        return False
    return time.time() - beat < stale_after()


def describe(owner: str | None, heartbeat: str | None) -> str:
    try:
        age = f"heartbeat {time.time() - float(heartbeat or ''):.0f} s ago"
    except ValueError:
        age = "no heartbeat"
    return f"{owner or 'an unknown process'} ({age})"


def tag_filter(tags: dict[str, str]) -> str:
    return " and ".join(f"tags.`{k}` = '{v}'" for k, v in tags.items())


class Lease:
    """This process's hold on one run; `check` before a write, `release` when done."""

    def __init__(self, client: MlflowClient, run_id: str) -> None:
        self.client = client
        self.run_id = run_id
        self.lost: str | None = None

    def _owner(self) -> tuple[str | None, str | None]:
        tags = retry(self.client.get_run, self.run_id).data.tags
        return tags.get(OWNER_TAG), tags.get(HEARTBEAT_TAG)

    def check(self) -> None:
        """LeaseLost if another process has taken the run over."""
        if self.lost is None:
            owner, heartbeat = self._owner()
            if owner != me():
                self.lost = (
                    f"run {self.run_id} was taken over by {describe(owner, heartbeat)}; this"
                    " process stops driving it"
                )
                _HEART.remove(self)
        if self.lost is not None:
            raise LeaseLost(self.lost)

    def beat(self) -> None:
        self.check()
        tag = RunTag(HEARTBEAT_TAG, str(int(time.time())))
        retry(self.client.log_batch, self.run_id, tags=[tag])

    def start(self) -> Lease:
        _HEART.add(self)
        return self

    def release(self) -> None:
        _HEART.remove(self)


class _Heart:
    """One daemon thread per process refreshing the heartbeat of every lease it holds."""

    def __init__(self) -> None:
        self.leases: set[Lease] = set()
        self.lock = threading.Lock()
        self.thread: threading.Thread | None = None
        self.pid = 0

    def add(self, lease: Lease) -> None:
        with self.lock:
            self.leases.add(lease)
            if self.thread is None or self.pid != os.getpid() or not self.thread.is_alive():
                self.pid = os.getpid()
                self.thread = threading.Thread(target=self._run, name="lcbench-lease", daemon=True)
                self.thread.start()

    def remove(self, lease: Lease) -> None:
        with self.lock:
            self.leases.discard(lease)

    def _run(self) -> None:
        while True:
            time.sleep(max(0.5, heartbeat_every()))
            with self.lock:
                leases = list(self.leases)
            for lease in leases:
                try:
                    lease.beat()
                except LeaseLost as exc:
                    log.error("%s", exc)
                except Exception as exc:  # the store is busy or away: the next beat tries again
                    log.warning("heartbeat of run %s not stored: %s", lease.run_id, exc)


_HEART = _Heart()


def claim_existing(client: MlflowClient, run) -> Lease | str:
    """Claim an existing run (an MLflow Run) for this process: a Lease, or the one-line reason
    it is driven elsewhere. A RUNNING run whose owner is alive is left alone."""
    run_id = run.info.run_id
    tags = run.data.tags
    owner, heartbeat = tags.get(OWNER_TAG), tags.get(HEARTBEAT_TAG)
    if run.info.status == "RUNNING" and owner != me() and alive(owner, heartbeat):
        return f"run {run_id} is being driven by {describe(owner, heartbeat)}"
    mine = owner_tags()
    retry(client.log_batch, run_id, tags=[RunTag(k, v) for k, v in mine.items()])
    time.sleep(settle())
    lease = Lease(client, run_id)
    owner, heartbeat = lease._owner()
    if owner != me():
        return f"run {run_id} was claimed by {describe(owner, heartbeat)} at the same time"
    if run.info.status == "RUNNING" and tags.get(OWNER_TAG):
        log.info("run %s: its owner %s is gone; taking it over", run_id, tags.get(OWNER_TAG))
    return lease.start()


def claim_settled(
    client: MlflowClient,
    experiment_id: str,
    identity: dict[str, str],
    run_id: str,
    finished_wins: bool = True,
) -> Lease | str:
    """For a run created with `owner_tags()` at least `settle()` seconds ago (time for a rival's
    run of the same identity to show): a Lease if it is the earliest RUNNING run of its
    identity with a live owner; else it is deleted and the reason (the winner) returned.

    With `finished_wins` (the caller found no finished run of the identity before creating
    its own, and would have skipped one) a FINISHED run of the identity wins too: a rival that
    started at the same moment can have created, trained and finished its run (a short one,
    or ours held up by the store's lock) before this search, and is then no longer RUNNING."""
    query = tag_filter(identity)
    runs = retry(client.search_runs, [experiment_id], filter_string=query, max_results=200)
    finished = [r for r in runs if r.info.status == "FINISHED" and r.info.run_id != run_id]
    if finished_wins and finished:
        return _lose(client, run_id, min(finished, key=_started), "and has finished")
    rivals = [
        r
        for r in runs
        if r.info.status == "RUNNING"
        and (
            r.info.run_id == run_id
            or alive(r.data.tags.get(OWNER_TAG), r.data.tags.get(HEARTBEAT_TAG))
        )
    ]
    rivals.sort(key=_started)
    if not rivals or rivals[0].info.run_id == run_id:
        return Lease(client, run_id).start()
    return _lose(client, run_id, rivals[0])


def _started(run) -> tuple:
    return run.info.start_time, run.info.run_id


def _lose(client: MlflowClient, run_id: str, winner, how: str = "") -> str:
    """Delete our run `run_id`, which `winner` (an MLflow Run) beat; the one-line reason."""
    retry(client.delete_run, run_id)
    owner = describe(winner.data.tags.get(OWNER_TAG), winner.data.tags.get(HEARTBEAT_TAG))
    return f"run {winner.info.run_id} was started at the same time by {owner} {how}".rstrip()
