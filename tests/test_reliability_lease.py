"""Who drives a run (lcbench.tracking.lease): a second process never drives a live run, a dead
owner's run is taken over at once, and of two runs started at the same moment one is kept.

Owners are real processes: a sleeping child stands for "another process that drives the run",
and one that has exited for "an owner killed with kill -9"."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO
from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.config import Config
from lcbench.stages.train import train_stages
from lcbench.tracking import lease
from lcbench.tracking.lease import HEARTBEAT_TAG, OWNER_TAG

TRAIN_KEYS = ("train/decisions", "train/avg_speed_mph", "train/return")


@pytest.fixture(autouse=True)
def _short_settle(monkeypatch):
    monkeypatch.setenv("LCBENCH_LEASE_SETTLE_S", "0.2")


@pytest.fixture(scope="module")
def _db(tmp_path_factory):
    uri = f"sqlite:///{tmp_path_factory.mktemp('lease') / 'mlflow.db'}"
    return uri, tracking.connect(uri)


@pytest.fixture
def store(_db, request):
    """(client, experiment id): an experiment of the test's own in the module's store."""
    uri, client = _db
    name = "".join(c if c.isalnum() else "_" for c in request.node.name)[:90]
    return client, tracking.ensure_experiment(client, name, uri)


def _owner_of(proc: subprocess.Popen) -> str:
    ticks = lease._start_ticks(proc.pid)
    assert ticks is not None
    return f"{socket.gethostname()}:{proc.pid}:{ticks}"


@pytest.fixture
def other_process():
    """A live process of this host (its owner id), standing for a second lcbench command."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        yield _owner_of(proc)
    finally:
        proc.kill()
        proc.wait(timeout=30)


@pytest.fixture
def dead_owner():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    owner = _owner_of(proc)
    proc.kill()  # kill -9
    proc.wait(timeout=30)
    return owner


def _tags(owner: str, beat: float | None = None) -> dict[str, str]:
    return {OWNER_TAG: owner, HEARTBEAT_TAG: str(int(beat if beat is not None else time.time()))}


def small(seed: int = 0) -> Config:
    cfg = Config()
    cfg.method.name = "dqn"
    cfg.seed = seed
    cfg.env.lap_length_m = 150.0
    cfg.agent.memory_size = 500
    cfg.train.episodes, cfg.train.checkpoint_every = 2, 1
    cfg.progress = False
    return cfg


def test_who_is_alive(other_process, dead_owner):
    assert lease.alive(lease.me(), None)
    assert lease.alive(other_process, None)  # same host: its process runs, whatever the beat
    assert not lease.alive(dead_owner, str(int(time.time())))  # gone: dead at once
    host, pid, start = other_process.rsplit(":", 2)
    assert not lease.alive(f"{host}:{pid}:{int(start) + 1}", None)  # a reused pid is not it
    now = time.time()
    assert lease.alive("node-elsewhere:123:456", str(int(now)))  # another host: by heartbeat
    assert not lease.alive("node-elsewhere:123:456", str(int(now - lease.stale_after() - 1)))
    assert not lease.alive(None, None) and not lease.alive("garbage", None)


def test_a_run_driven_by_a_live_process_is_not_claimed(store, other_process):
    client, exp_id = store
    run = tracking.start_run(client, exp_id, "r", _tags(other_process))
    found = client.get_run(run.run_id)
    claim = tracking.claim_run(client, found)
    assert isinstance(claim, str)
    assert claim.startswith(f"run {run.run_id} is being driven by {other_process} (heartbeat")
    assert client.get_run(run.run_id).data.tags[OWNER_TAG] == other_process  # untouched


def test_a_dead_owners_run_is_taken_over_at_once(store, dead_owner):
    client, exp_id = store
    run = tracking.start_run(client, exp_id, "r", _tags(dead_owner))  # RUNNING, owner killed
    claim = tracking.claim_run(client, client.get_run(run.run_id))
    assert isinstance(claim, tracking.Run)
    assert client.get_run(run.run_id).data.tags[OWNER_TAG] == lease.me()
    claim.finish()


def test_of_two_runs_started_at_once_the_earliest_is_kept(store, other_process):
    client, exp_id = store
    identity = {"lcbench.config_hash": "h", "lcbench.stage": "train"}
    theirs = client.create_run(
        exp_id, start_time=int(time.time() * 1000) - 1000, tags={**identity, **_tags(other_process)}
    )
    mine = tracking.start_owned_run(client, exp_id, "mine", identity, identity)
    assert isinstance(mine, str)
    assert mine.startswith(f"run {theirs.info.run_id} was started at the same time by")
    active = client.search_runs([exp_id], "tags.`lcbench.config_hash` = 'h'")
    assert [r.info.run_id for r in active] == [theirs.info.run_id]  # ours deleted


def test_a_rival_run_that_finished_during_the_wait_wins(store, other_process):
    """Launched at once, a rival can create, train and finish a short run before our wait ends
    (our create held up by the store's lock, say): no longer RUNNING, it still wins, ours is
    deleted. Where finished runs are not skipped (`finished_wins=False`), it is no rival."""
    client, exp_id = store
    identity = {"lcbench.config_hash": "f", "lcbench.stage": "train"}
    theirs = client.create_run(exp_id, tags={**identity, **_tags(other_process)})
    client.set_terminated(theirs.info.run_id, "FINISHED")
    mine = tracking.start_owned_run(client, exp_id, "mine", identity, identity)
    assert isinstance(mine, str)
    assert mine.startswith(f"run {theirs.info.run_id} was started at the same time by")
    assert mine.endswith("and has finished")
    active = client.search_runs([exp_id], "tags.`lcbench.config_hash` = 'f'")
    assert [r.info.run_id for r in active] == [theirs.info.run_id]  # ours deleted
    (again,) = tracking.start_owned_runs(client, exp_id, [("again", identity, identity)], False)
    assert isinstance(again, tracking.Run)
    again.finish()


def test_a_run_taken_over_is_given_up_without_another_write(store, other_process):
    client, exp_id = store
    identity = {"lcbench.config_hash": "t", "lcbench.stage": "train"}
    run = tracking.start_owned_run(client, exp_id, "mine", identity, identity)
    assert isinstance(run, tracking.Run)
    run.check_lease()
    client.set_tag(run.run_id, OWNER_TAG, other_process)  # its heartbeat stalled, say
    with pytest.raises(tracking.LeaseLost, match=f"taken over by {other_process}"):
        run.check_lease()
    run.finish("KILLED")  # the new owner's run: its status is not ours to set
    assert client.get_run(run.run_id).info.status == "RUNNING"


def test_a_heartbeat_refreshes_the_lease_until_it_is_taken_over(store, other_process):
    """What the heartbeat thread does every LCBENCH_LEASE_HEARTBEAT_S."""
    client, exp_id = store
    identity = {"lcbench.config_hash": "b", "lcbench.stage": "train"}
    run = tracking.start_owned_run(client, exp_id, "mine", identity, identity)
    client.set_tag(run.run_id, HEARTBEAT_TAG, "1000")  # long ago
    run.lease.beat()
    beat = float(client.get_run(run.run_id).data.tags[HEARTBEAT_TAG])
    assert time.time() - beat < 60
    client.set_tag(run.run_id, OWNER_TAG, other_process)
    with pytest.raises(tracking.LeaseLost):
        run.lease.beat()
    assert client.get_run(run.run_id).data.tags[HEARTBEAT_TAG] == str(int(beat))  # no write
    assert run.lease not in lease._HEART.leases


def test_a_seed_driven_elsewhere_is_skipped_and_the_others_train(store, other_process):
    client, exp_id = store
    cfgs = [small(0), small(1)]
    labels = [tracking.run_labels(c) for c in cfgs]
    busy = tracking.start_run(
        client,
        exp_id,
        "busy",
        {**tracking.run_tags(cfgs[0], labels[0], "train"), **_tags(other_process)},
    )
    results = train_stages(cfgs, client, exp_id, labels, progress=False)
    assert [r.status for r in results] == ["not_started", "finished"]
    assert results[0].run_id == busy.run_id
    assert results[0].reason.startswith(f"run {busy.run_id} is being driven by {other_process}")
    assert client.get_metric_history(busy.run_id, "train/decisions") == []
    steps = [m.step for m in client.get_metric_history(results[1].run_id, "train/decisions")]
    assert sorted(steps) == [0, 1]


def test_the_job_exits_non_zero_listing_the_seed_driven_elsewhere(tmp_path, other_process):
    from pipelines._common import RunFailed
    from pipelines.train import train_and_test

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = small(0)
    cfg.tracking.uri = uri
    cfg.train.test_after = True
    cfg.test.episodes = 1
    client = tracking.connect(uri)
    exp_id = tracking.ensure_experiment(client, cfg.tracking.experiment, uri)
    labels = tracking.run_labels(cfg)
    tags = {**tracking.run_tags(cfg, labels, "train"), **_tags(other_process)}
    busy = tracking.start_run(client, exp_id, "busy", tags)
    with pytest.raises(RunFailed) as err:
        train_and_test(cfg, {})
    assert str(err.value).startswith(f"seed 0: run {busy.run_id} is being driven by")
    stages = [r.data.tags.get("lcbench.stage") for r in client.search_runs([exp_id])]
    assert stages == ["train"]  # no test of a run this job did not train


def test_a_test_run_in_progress_elsewhere_is_not_run_twice(store, other_process):
    from lcbench.stages import evaluate_stage

    client, exp_id = store
    cfg = small(0)
    cfg.method.name = "keep_lane"
    cfg.test.episodes = 1
    labels = tracking.run_labels(cfg)
    busy = tracking.start_run(
        client, exp_id, "busy", {**tracking.run_tags(cfg, labels, "test"), **_tags(other_process)}
    )
    result = evaluate_stage(cfg, client, exp_id, labels, progress=False)
    assert result.status == "not_started" and result.run_id == busy.run_id
    assert [r.info.run_id for r in client.search_runs([exp_id])] == [busy.run_id]


def _wait_for_running_train_run(db, first, timeout: float = 180.0) -> None:
    """Until the first process's train run is in the store, RUNNING (read only once the store
    is there: a client would create an empty one)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert first.poll() is None, "the first process ended before its run appeared"
        if db.exists():
            client = MlflowClient(tracking_uri=f"sqlite:///{db}")
            exp = client.get_experiment_by_name("lcbench")
            query = "tags.`lcbench.stage` = 'train' and attributes.status = 'RUNNING'"
            if exp is not None and client.search_runs([exp.experiment_id], query):
                return
        time.sleep(0.2)
    raise AssertionError("the first process's train run did not appear")


def _launch_twice(spawn, uri: str, tmp_path, tag: str, staggered: bool = False):
    """The same command twice: at once, or (`staggered`) the second once the first has
    created its train run and waits 60 s to settle its claim on it, so that the second
    meets a run driven by a live owner."""
    cmd = [
        sys.executable,
        "-m",
        "pipelines.train",
        "method=dqn",
        "env=smoke",
        "agent=dqn_fast",
        "train.episodes=3",
        "train.checkpoint_every=1",
        "test.episodes=2",
        "progress=false",
        f"tracking.uri={uri}",
    ]

    def start(i: int, settle: str = "0.2"):
        return spawn(
            [*cmd, f"hydra.run.dir={tmp_path / f'{tag}{i}'}"],
            cwd=REPO,
            env={**os.environ, "LCBENCH_LEASE_SETTLE_S": settle},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    if staggered:
        first = start(0, settle="60")
        _wait_for_running_train_run(Path(uri.removeprefix("sqlite:///")), first)
        procs = [first, start(1)]
    else:
        procs = [start(0), start(1)]
    return [(p, *p.communicate(timeout=540)) for p in procs]


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize(
    "fresh, staggered",
    [(True, False), (False, False), (True, True)],
    ids=["fresh store", "existing store", "second while the first drives"],
)
def test_the_same_command_twice_at_once_drives_one_run(tmp_path, spawn, fresh, staggered):
    """A duplicate launch: one FINISHED train run and one FINISHED test run, every episode
    logged once; a process that found the run driven by the other says so in one line.

    Launched at once, which of them meets the other's run (exit 1) or finds it finished (both
    exit 0) is the race's; launched second while the first holds its run, the second exits 1
    every time, so that branch is always checked."""
    db = tmp_path / "mlflow.db"
    uri = f"sqlite:///{db}"
    if not fresh:  # a store that already has the experiment and another config's run
        client = tracking.connect(uri)
        exp_id = tracking.ensure_experiment(client, "lcbench", uri)
        tracking.start_run(client, exp_id, "other", {"lcbench.stage": "train"}).finish()
    tag = ("fresh" if fresh else "existing") + ("-staggered" if staggered else "")
    done = _launch_twice(spawn, uri, tmp_path, tag, staggered)
    for proc, _, err in done:
        assert proc.returncode in (0, 1), err[-3000:]
        if proc.returncode == 1:  # it met the other process's run: one line naming it
            lines = err.strip().splitlines()
            assert len(lines) == 1, err[-3000:]
            assert "being driven by" in lines[0] or "at the same time by" in lines[0]
    assert 0 in [proc.returncode for proc, _, _ in done]
    if staggered:
        assert [proc.returncode for proc, _, _ in done] == [0, 1], [e[-3000:] for *_, e in done]
        assert "being driven by" in done[1][2]
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("lcbench")
    runs = client.search_runs([exp.experiment_id], "tags.`lcbench.method` = 'dqn'")
    by_stage = {}
    for run in runs:
        by_stage.setdefault(run.data.tags["lcbench.stage"], []).append(run)
    assert sorted(by_stage) == ["test", "train"]
    (train,), (test,) = by_stage["train"], by_stage["test"]
    assert train.info.status == test.info.status == "FINISHED"
    for key in TRAIN_KEYS:
        steps = sorted(m.step for m in client.get_metric_history(train.info.run_id, key))
        assert steps == [0, 1, 2], key
    steps = sorted(m.step for m in client.get_metric_history(test.info.run_id, "test/return"))
    assert steps == [0, 1]
