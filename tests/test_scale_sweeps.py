"""A sweep as an MLflow parent run and as one console line per finished point.

The parent is found again by the sweep's hash (a rerun files its points under the same run, a
different sweep gets its own), its points' runs are its children, the report never takes it
for a point; each finished point prints one line with the sweep's progress and an ETA, and the
jobs' log files hold the full result, in plain text."""

from __future__ import annotations

import json
import logging
import re
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from conftest import REPO
from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.config import Config
from lcbench.names import PARENT_RUN_TAG, SWEEP_HASH_TAG, SWEEP_STAGE, SWEEP_WALL
from lcbench.report.data import load_runs
from lcbench.tracking import lease
from lcbench.tracking.sweep import open_sweep_run, sweep_hash, sweep_params
from pipelines import _sweep
from pipelines._common import quiet_dependencies

# [12/40] rule_dqn reward=paper seed=3: 43.1 MPH, 20.7 lane changes, safety 1.00, 6.4 min | ETA 2 h
LINE = re.compile(
    r"^\[(?P<k>\d+)/(?P<n>\d+)\] (?P<method>\w+) reward=(?P<reward>\w+) seed=(?P<seed>\d+): "
    r"(?P<mph>\d+\.\d) MPH, (?P<lc>\d+\.\d) lane changes, safety (?P<safety>[01]\.\d\d), "
    r"(?P<tail>[0-9.]+ min|skipped \(finished before\))(?: \| ETA (?P<eta>.+))?$"
)


@pytest.fixture
def store(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    return client, tracking.ensure_experiment(client, "lcbench", uri), uri


def _sweep_runs(client: MlflowClient, exp_id: str) -> list:
    return client.search_runs([exp_id], f"tags.`lcbench.stage` = '{SWEEP_STAGE}'")


def test_a_sweep_is_what_it_sweeps_not_where_it_is_recorded():
    params = sweep_params(
        ["method=dqn,rule_dqn", "seed=0,1", "tracking.uri=sqlite:////x.db", "progress=false"]
    )
    assert params == {"method": "dqn,rule_dqn", "seed": "0,1"}
    assert sweep_params(["seed=0", "seed=0,1"]) == {"seed": "0,1"}  # the command line wins
    digest = sweep_hash("train", "smoke", params)
    assert digest == sweep_hash("train", "smoke", dict(reversed(params.items())))
    assert digest != sweep_hash("evaluate", "smoke", params)
    assert digest != sweep_hash("train", "paper_table", params)
    assert digest != sweep_hash("train", "smoke", {**params, "seed": "0,1,2"})


def test_the_same_sweep_finds_its_parent_again_and_another_gets_its_own(store):
    client, exp_id, _ = store
    params = {"method": "dqn,rule_dqn", "seed": "0,1"}
    first = open_sweep_run(client, exp_id, "train", "smoke", params)
    assert first.session == 0 and not first.resumed
    run = client.get_run(first.run_id)
    assert run.info.status == "RUNNING" and run.data.params == params
    assert run.data.tags["lcbench.stage"] == SWEEP_STAGE
    assert run.data.tags["lcbench.experiment"] == "smoke"
    assert run.data.tags[SWEEP_HASH_TAG] == sweep_hash("train", "smoke", params)
    first.finish({"points": 4, "finished": 3, "skipped": 0, "failed": 1}, "FAILED")

    again = open_sweep_run(client, exp_id, "train", "smoke", params)
    assert again.run_id == first.run_id and again.session == 1
    assert client.get_run(again.run_id).info.status == "RUNNING"
    again.finish({"points": 4, "finished": 1, "skipped": 3})
    run = client.get_run(first.run_id)
    assert run.info.status == "FINISHED"
    skipped = client.get_metric_history(first.run_id, "sweep/skipped")
    assert sorted((m.step, m.value) for m in skipped) == [(0, 0.0), (1, 3.0)]
    assert len(client.get_metric_history(first.run_id, SWEEP_WALL)) == 2

    other = open_sweep_run(client, exp_id, "train", "smoke", {**params, "seed": "2"})
    assert other.run_id != first.run_id
    assert len(_sweep_runs(client, exp_id)) == 2


def test_two_launches_of_one_sweep_at_once_share_one_parent(store):
    client, exp_id, uri = store
    params = {"method": "keep_lane", "seed": "0,1"}

    def launch(_):
        return open_sweep_run(tracking.connect(uri), exp_id, "train", "race", params).run_id

    with ThreadPoolExecutor(2) as pool:
        ids = set(pool.map(launch, range(2)))
    assert len(ids) == 1
    assert [r.info.run_id for r in _sweep_runs(client, exp_id)] == list(ids)


def test_a_points_runs_are_children_and_the_report_ignores_the_parent(store):
    client, exp_id, uri = store
    parent = open_sweep_run(client, exp_id, "train", "smoke", {"seed": "0"})
    cfg = Config()
    cfg.method.name = "keep_lane"
    cfg.tracking.parent_run_id = parent.run_id
    labels = tracking.run_labels(cfg)
    child = tracking.start_run(client, exp_id, "child", tracking.run_tags(cfg, labels, "test"))
    child.finish()
    parent.finish({"points": 1, "finished": 1})
    assert client.get_run(child.run_id).data.tags[PARENT_RUN_TAG] == parent.run_id
    cfg.tracking.parent_run_id = None
    assert PARENT_RUN_TAG not in tracking.run_tags(cfg, labels, "test")
    data = load_runs(uri, progress=False)
    assert list(data.runs["run_id"]) == [child.run_id]


def test_after_a_ctrl_c_the_runs_of_stopped_workers_are_marked_killed(store):
    client, exp_id, _ = store
    parent = open_sweep_run(client, exp_id, "train", "smoke", {"seed": "0,1"})
    here = socket.gethostname()
    now = str(int(time.time()))
    drivers = {
        "stopped worker": (f"{here}:4194305:1", now),  # beyond Linux's largest pid
        "this process": (lease.me(), now),
        "elsewhere, beating": ("elsewhere:7:1", now),
        "elsewhere, silent": ("elsewhere:7:1", str(int(time.time()) - 3600)),
    }
    runs = {}
    for name, (owner, beat) in drivers.items():
        tags = {PARENT_RUN_TAG: parent.run_id, lease.OWNER_TAG: owner, lease.HEARTBEAT_TAG: beat}
        runs[name] = client.create_run(exp_id, tags=tags, run_name=name).info.run_id
    finished = client.create_run(exp_id, tags={PARENT_RUN_TAG: parent.run_id}).info.run_id
    client.set_terminated(finished)
    outside = client.create_run(exp_id, tags={lease.OWNER_TAG: f"{here}:4194305:1"}).info.run_id
    _sweep.close_parent(parent, [_record(0)], interrupted=True)
    status = {name: client.get_run(run_id).info.status for name, run_id in runs.items()}
    assert status == {
        "stopped worker": "KILLED",
        "this process": "RUNNING",
        "elsewhere, beating": "RUNNING",
        "elsewhere, silent": "KILLED",
    }
    assert client.get_run(finished).info.status == "FINISHED"
    assert client.get_run(outside).info.status == "RUNNING"  # not one of this sweep's
    assert client.get_run(parent.run_id).info.status == "KILLED"


def _record(num, status="COMPLETED", method="dqn", seconds=60.0, ran=True, started=None):
    return {
        "num": num,
        "status": status,
        "started": started if started is not None else time.time() - seconds,
        "seconds": seconds,
        "log": f"/sweep/{num}/train.log",
        "method": method,
        "reward": "paper",
        "seeds": [num],
        "overrides": [f"method={method}", f"seed={num}", "agent.lr=0.001", "env=smoke"],
        "result": {
            "ran": ran,
            "tests": 1,
            "test/mean_avg_speed_mph": 43.14,
            "test/mean_lane_changes": 20.66,
            "test/safety_rate": 1.0,
        },
    }


def _write(sweep_dir, record):
    _sweep.write_record(sweep_dir / str(record["num"]), record)


def test_one_line_per_finished_point_with_progress_and_eta(tmp_path):
    sweep_dir = tmp_path / "sweep"
    sweep_dir.mkdir()
    plan = [["method=keep_lane", "seed=0"]] + [["method=dqn", f"seed={s}"] for s in range(1, 5)]
    (sweep_dir / _sweep.PLAN_FILE).write_text(json.dumps({"jobs": plan}))
    progress = _sweep.Progress(sweep_dir, {"method", "seed", "agent.lr"})
    now = time.time()
    _write(sweep_dir, _record(0, method="keep_lane", seconds=6.0, started=now - 390.0))
    _write(sweep_dir, _record(1, seconds=384.0, started=now - 384.0))
    _write(sweep_dir, _record(2, status="RUNNING", started=now - 84.0))
    first = progress.poll()
    assert progress.poll() == []  # each point once
    # left: 300 s of #2, 384 s each for #3 and #4, over the 2 jobs seen running at once
    assert first == [
        "[1/5] keep_lane reward=paper seed=0 agent.lr=0.001: 43.1 MPH, 20.7 lane changes,"
        " safety 1.00, 0.1 min | ETA 8.9 min",
        "[2/5] dqn reward=paper seed=1 agent.lr=0.001: 43.1 MPH, 20.7 lane changes,"
        " safety 1.00, 6.4 min | ETA 8.9 min",
    ]
    _write(sweep_dir, _record(2, seconds=384.0))
    _write(sweep_dir, _record(3, ran=False, seconds=1.0))
    _write(sweep_dir, {**_record(4), "status": "FAILED", "error": "bad input: agent.lr=0.0"})
    lines = progress.poll()
    assert lines[0].endswith(", 6.4 min | ETA 0.0 min")
    assert lines[1].endswith("safety 1.00, skipped (finished before) | ETA 0.0 min")
    assert lines[2] == (
        "[5/5] dqn reward=paper seed=4 agent.lr=0.001: FAILED: bad input: agent.lr=0.0"
        " (log: /sweep/4/train.log)"
    )
    outcomes = [_sweep.outcome(r) for r in _sweep.read_records(sweep_dir)]
    assert outcomes == ["finished", "finished", "finished", "skipped", "failed"]


def test_the_eta_expects_a_baseline_to_take_a_baselines_time():
    """Points of a kind not measured yet take the mean of those that learn as they do or not;
    a baseline with no baseline measured takes the shortest point, not a training run's."""
    plan = [["method=dqn", "seed=0"], ["method=rule_dqn", "seed=0"], ["method=keep_lane", "seed=0"]]
    plan += [["method=mobil", "seed=0"], ["method=rules_only", "seed=0"]]
    now = 10_000.0
    records = [
        {"num": 0, "status": "COMPLETED", "seconds": 400.0, "started": now - 800.0},
        {"num": 1, "status": "COMPLETED", "seconds": 200.0, "started": now - 400.0},
    ]
    records = [{**r, "result": {"ran": True}} for r in records]
    # three baselines left, none measured: 200 s each (the shortest), one job at a time
    assert _sweep.eta_seconds(records, plan, now) == 3 * 200.0
    records.append(
        {"num": 2, "status": "COMPLETED", "seconds": 20.0, "started": now, "result": {"ran": True}}
    )
    assert _sweep.eta_seconds(records, plan, now) == 2 * 20.0  # mobil, rules_only: as keep_lane
    plan.append(["method=dqn", "seed=1"])
    assert _sweep.eta_seconds(records, plan, now) == 2 * 20.0 + 400.0
    plan.append(["method=rule_dqn", "seed=1", "agent.lr=0.01"])
    assert _sweep.eta_seconds(records, plan, now) == 2 * 20.0 + 400.0 + 200.0


def test_a_point_whose_training_was_copied_is_no_measure_for_the_eta():
    """A point whose train runs were copied (lcbench.stages.train) took seconds: the points
    still to train are expected to take what a trained one took, and its line says why."""
    plan = [["method=dqn", f"reward={r}"] for r in ("paper", "chain_collision", "heavy_collision")]
    now = 10_000.0
    records = [
        {"num": 0, "status": "COMPLETED", "seconds": 600.0, "started": now - 900.0},
        {"num": 1, "status": "COMPLETED", "seconds": 15.0, "started": now - 15.0},
    ]
    records[0]["result"], records[1]["result"] = (
        {"ran": True},
        {"ran": True, "copied": 3, "tests": 3},
    )
    assert _sweep.eta_seconds(records, plan, now) == 600.0
    assert _sweep.what_it_did(records[1]) == (
        "3 train runs copied (same rewards as finished ones), 0.2 min"
    )


def test_durations_read_as_a_person_would():
    assert _sweep.duration(384) == "6.4 min"
    assert _sweep.duration(25 * 60 + 10) == "25 min"
    assert _sweep.duration(72 * 60) == "1 h 12 min"


def test_log_files_get_torchrls_warnings_without_colour_codes(tmp_path):
    import torchrl  # noqa: F401  (its logger and coloured handler exist once it is imported)

    root = logging.getLogger()
    handler = logging.FileHandler(tmp_path / "job.log")
    root.addHandler(handler)
    try:
        quiet_dependencies()
        _sweep.plain_log_files()
        logging.getLogger("torchrl").warning("a TorchRL warning")
        logging.getLogger("lcbench").warning("\x1b[92mgreen\x1b[0m text")
    finally:
        root.removeHandler(handler)
        handler.close()
    text = (tmp_path / "job.log").read_text()
    assert "a TorchRL warning" in text and "green text" in text
    assert "\x1b[" not in text
    assert not logging.getLogger("torchrl").handlers  # its coloured console handler is gone


def _sweep_cmd(tmp_path, name, uri, *points):
    return (
        "pipelines.train",
        "--multirun",
        "env=smoke",
        "agent=dqn_fast",
        "train.episodes=1",
        "test.episodes=1",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={tmp_path / name}",
        *points,
    )


def _lines(stdout: str) -> list[re.Match]:
    return [m for m in map(LINE.match, stdout.splitlines()) if m]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_sweep_is_one_parent_run_found_again_and_tells_its_progress(run_pipeline, tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    points = ("method=keep_lane,dqn", "seed=0,1")
    first = run_pipeline(*_sweep_cmd(tmp_path, "first", uri, *points))
    assert first.returncode == 0, first.stderr[-3000:]
    lines = _lines(first.stdout)
    assert sorted(int(m["k"]) for m in lines) == [1, 2, 3, 4], first.stdout
    assert {m["n"] for m in lines} == {"4"}
    assert sorted((m["method"], m["seed"]) for m in lines) == sorted(
        (m, s) for m in ("keep_lane", "dqn") for s in "01"
    )
    assert all(m["tail"].endswith(" min") and m["reward"] == "paper" for m in lines)
    assert lines[-1]["eta"] is None and lines[0]["eta"] is not None
    # nothing else of the jobs on the console: no JSON, no INFO lines, no progress bars
    assert "{" not in first.stdout and "[lcbench][INFO]" not in first.stdout + first.stderr
    assert "it/s" not in first.stderr
    logs = list((tmp_path / "first").rglob("train.log"))
    assert len(logs) == 4
    for path in logs:
        text = path.read_text()
        assert "\x1b[" not in text
        assert "point result: {" in text  # the full result, in the point's own log
        json.loads(text.split("point result: ", 1)[1].splitlines()[0])

    client = MlflowClient(tracking_uri=uri)
    exp_id = client.get_experiment_by_name("lcbench").experiment_id
    (parent,) = _sweep_runs(client, exp_id)
    assert parent.info.status == "FINISHED"
    assert parent.data.params == {
        "agent": "dqn_fast",
        "env": "smoke",
        "method": "keep_lane,dqn",
        "seed": "0,1",
        "test.episodes": "1",
        "train.episodes": "1",
    }
    points_runs = client.search_runs([exp_id], "tags.`lcbench.stage` != 'sweep'")
    assert len(points_runs) == 6  # dqn: train and test per seed; keep_lane: a test per seed
    assert {r.data.tags[PARENT_RUN_TAG] for r in points_runs} == {parent.info.run_id}
    assert parent.data.metrics["sweep/points"] == parent.data.metrics["sweep/finished"] == 4
    assert parent.data.metrics["sweep/skipped"] == parent.data.metrics["sweep/failed"] == 0
    assert 0 < parent.data.metrics[SWEEP_WALL] < 900

    again = run_pipeline(*_sweep_cmd(tmp_path, "again", uri, *points))  # elsewhere, same sweep
    assert again.returncode == 0, again.stderr[-3000:]
    lines = _lines(again.stdout)
    assert len(lines) == 4 and all(m["tail"] == "skipped (finished before)" for m in lines)
    (same,) = _sweep_runs(client, exp_id)
    assert same.info.run_id == parent.info.run_id
    assert same.data.metrics["sweep/skipped"] == 4 and same.data.metrics["sweep/finished"] == 0
    assert len(client.get_metric_history(parent.info.run_id, SWEEP_WALL)) == 2
    assert len(client.search_runs([exp_id], "tags.`lcbench.stage` != 'sweep'")) == 6

    other = run_pipeline(*_sweep_cmd(tmp_path, "other", uri, "method=keep_lane", "seed=2"))
    assert other.returncode == 0, other.stderr[-3000:]
    (line,) = _lines(other.stdout)
    assert (line["k"], line["n"], line["seed"]) == ("1", "1", "2")
    parents = {r.info.run_id: r for r in _sweep_runs(client, exp_id)}
    assert len(parents) == 2
    (new,) = set(parents) - {parent.info.run_id}
    (child,) = client.search_runs([exp_id], "tags.`lcbench.seed` = '2'")
    assert child.data.tags[PARENT_RUN_TAG] == new


def test_the_eta_scales_each_point_by_the_sweepers_estimate():
    """one_at_a_time's jobs are all of one kind (DQN pooled with rule-based DQN), but the
    published code's network costs ~10x the paper's: with the sweeper's estimates a point
    takes its estimate at the measured seconds per estimated second, of its kind, else all."""
    plan = [["method=dqn", f"world={w}"] for w in ("keras_network", "default", "no_yield")]
    plan.append(["method=keep_lane", "world=default"])
    estimates = [1000.0, 100.0, 100.0, 5.0]
    now = 10_000.0
    records = [
        {"num": 1, "status": "COMPLETED", "seconds": 300.0, "started": now - 300.0},
        {"num": 0, "status": "RUNNING", "started": now - 1000.0},
    ]
    records = [{**r, "result": {"ran": True}} for r in records]
    # no_yield as default (300 s); keras_network 3,000 s, 1,000 of them run; keep_lane 15 s
    assert _sweep.eta_seconds(records, plan, now, estimates) == 2000.0
    assert _sweep.eta_seconds(records, plan, now) == 300.0  # without: the kind's mean
    records.append(
        {"num": 3, "status": "COMPLETED", "seconds": 10.0, "started": now, "result": {"ran": True}}
    )
    assert _sweep.eta_seconds(records, plan, now, estimates) == 2000.0  # keep_lane's own ratio
    assert _sweep.eta_seconds(records, plan, now, estimates[:3]) == 300.0  # not the plan's


def test_a_process_freezes_its_heap_before_its_final_collections():
    """The stages and every command register gc.freeze at exit (lcbench.process), and it runs
    before the handlers registered earlier, not before exit: a sweep waits for its workers'
    exits, which otherwise walk their whole heap."""
    code = "\n".join(
        [
            "import atexit, gc",
            "atexit.register(lambda: print('at exit', gc.get_freeze_count() > 0, flush=True))",
            "from lcbench.process import configure_process, freeze_heap_at_exit",
            "freeze_heap_at_exit(); configure_process(1); freeze_heap_at_exit()",
            "print('before exit', gc.get_freeze_count())",
        ]
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.splitlines() == ["before exit 0", "at exit True"]
