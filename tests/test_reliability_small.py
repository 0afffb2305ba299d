"""Issue 15's small ones: names that would become paths, the report's output folder, a failed
report's leftovers, Hydra's errors as one line, and Ctrl-C in a sweep (also while Hydra
composes a point, in the command's process or in a sweep's worker) and while a command is
still importing."""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import REPO
from hydra.core.global_hydra import GlobalHydra
from joblib import Parallel, delayed
from mlflow.entities import Metric

import pipelines
import pipelines.report
from lcbench import tracking
from lcbench.errors import ConfigError
from lcbench.names import SWEEP_STAGE, TAGS
from lcbench.report.build import ReportConfig, build_report, check_report_config
from pipelines import _common


def test_an_experiment_name_that_would_be_a_path_is_refused(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    for name in ["../../../../outside", "a/b", "a\\b", "..", ".hidden", "x" * 101]:
        with pytest.raises(tracking.TrackingError, match="cannot be a folder of the artifact"):
            tracking.ensure_experiment(client, name, uri)
    assert [e.name for e in client.search_experiments()] == ["Default"]
    assert not (tmp_path / "mlartifacts").exists()
    assert [p.name for p in tmp_path.parent.iterdir() if p.name == "outside"] == []


@pytest.mark.parametrize(
    "key",
    [
        "paper_experiment",
        "ablation_experiment",
        "report_mlflow_experiment",
        "experiment_name",
        "mlflow_experiments",
        "ablation_fill_from",
    ],
)
def test_the_reports_experiment_names_are_checked(key):
    value = ["../up"] if key in ("mlflow_experiments", "ablation_fill_from") else "../up"
    with pytest.raises(ConfigError, match=f"^{key}='../up': expected a name"):
        check_report_config(replace(ReportConfig(), **{key: value}))


def test_the_reports_out_dir(tmp_path, caplog):
    a_file = tmp_path / "file.txt"
    a_file.write_text("mine")
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        check_report_config(ReportConfig(out_dir=str(a_file)))
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(ConfigError, match="neither empty nor an earlier report"):
        check_report_config(ReportConfig(out_dir=str(foreign)))
    earlier = tmp_path / "old_report"
    earlier.mkdir()
    (earlier / "index.html").write_text("<html></html>")
    check_report_config(ReportConfig(out_dir=str(earlier)))  # an earlier report: rewritten
    check_report_config(ReportConfig(out_dir=str(tmp_path / "new")))  # not there yet
    check_report_config(ReportConfig(out_dir=str(REPO / "reports")))  # inside the project


def test_a_failed_report_leaves_no_empty_folders(tmp_path, caplog):
    """The store is an unrelated SQLite file (refused): the report fails after making its
    output folders, and takes them away again; it warned first that it writes outside."""
    db = tmp_path / "other.db"
    with sqlite3.connect(db) as con:
        con.execute("create table notes (text)")
    out = tmp_path / "report"
    cfg = ReportConfig(tracking_uri=f"sqlite:///{db}", out_dir=str(out), progress=False)
    with caplog.at_level(logging.WARNING, logger="lcbench.report"):
        with pytest.raises(tracking.TrackingError, match="without MLflow's schema"):
            build_report(cfg)
    assert not out.exists()
    assert any("outside the project" in r.getMessage() for r in caplog.records)
    with sqlite3.connect(db) as con:  # and MLflow added nothing to the file
        tables = {r[0] for r in con.execute("select name from sqlite_master")}
    assert tables == {"notes"}


def test_a_bad_report_key_is_one_line(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["lcbench-report", "foo=1"])
    with pytest.raises(SystemExit) as exit_:
        pipelines.report.main()
    lines = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("lcbench-report: error: ") and "foo" in lines[0]


def _ctrl_c_when(spawn, args, ready, env=None, poll_s=0.2) -> tuple[str, str]:
    """Run `python -m <args>` from the repository root in its own process group, press Ctrl-C
    (SIGINT to the whole group, as a terminal does) once `ready()` holds, and return its stdout
    and stderr after checking that it exited 130 without a traceback."""
    proc = spawn(
        [sys.executable, "-m", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "SDL_VIDEODRIVER": "dummy", **(env or {})},
    )
    deadline = time.monotonic() + 400
    while not ready() and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(poll_s)
    assert proc.poll() is None, "it ended before it was ready for the Ctrl-C"
    os.killpg(proc.pid, signal.SIGINT)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:  # say what it was doing, not only that it hung
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        pytest.fail(f"still running 120 s after the Ctrl-C; its stderr:\n{stderr[-3000:]}")
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr + stdout, stderr[-3000:]
    return stdout, stderr


def _ended(sweep) -> bool:
    """Whether a point of the sweep has ended (its record says RUNNING until then)."""
    return any(
        json.loads(p.read_text())["status"] != "RUNNING"
        for p in sweep.rglob(".lcbench_status.json")
    )


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ctrl_c_in_a_sweep_says_it_was_interrupted_and_exits_130(tmp_path, spawn):
    sweep = tmp_path / "sweep"
    args = [
        "pipelines.train",
        "--multirun",
        "method=keep_lane,mobil",
        "env=smoke",
        "test.episodes=4",
        "progress=false",
        "hydra.launcher.n_jobs=1",
        f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}",
        f"hydra.sweep.dir={sweep}",
    ]
    stdout, stderr = _ctrl_c_when(spawn, args, lambda: _ended(sweep), poll_s=0.05)
    assert "all 2 points finished" not in stderr + stdout
    summary = [line for line in stderr.splitlines() if line.startswith("lcbench-train: sweep")]
    assert len(summary) == 1, stderr[-3000:]
    assert "interrupted; 1 point finished before it: #0 " in summary[0]
    finished = summary[0].split("#0 ", 1)[1].split(";", 1)[0]
    assert "method=keep_lane" in finished and "mobil" not in finished


def _ctrl_c_at_call(position: int, modules: tuple[str, ...] = _common._CONFIG_CODE):
    """A trace function that sends this process SIGINT at the `position`-th call into
    `modules` (config code unless told; -1: never), counting the calls in `.calls`."""

    def trace(frame, event, arg):
        if frame.f_globals.get("__name__", "").startswith(modules):
            trace.calls += 1
            if trace.calls == position:
                sys.settrace(None)
                signal.raise_signal(signal.SIGINT)

    trace.calls = 0
    return trace


def _traced(trace, fn, *args, **kwargs):
    """fn(*args, **kwargs) with `trace` as this thread's trace function, removed after."""
    sys.settrace(trace)
    try:
        return fn(*args, **kwargs)
    finally:
        sys.settrace(None)


def _compose_with_ctrl_c_at(position: int):
    """The outcome of a sweep point's composition with a Ctrl-C at `position`."""
    GlobalHydra.instance().clear()
    try:
        trace = _ctrl_c_at_call(position)
        return _traced(trace, _common.compose_config, "config", POINT, hydra=True)
    finally:
        GlobalHydra.instance().clear()


POINT = ["method=mobil", "env=smoke"]


def _positions(spread: int = 110) -> range:
    """`spread` places spread over one composition's calls into config code."""
    counting = _ctrl_c_at_call(-1)
    _traced(counting, _common.compose_config, "config", POINT, hydra=True)
    return range(1, counting.calls, counting.calls // spread)


def _outcome(position: int, held: bool, wait: bool = False) -> str:
    """What a Ctrl-C at `position` of a composition comes out as, the composition run inside
    `interrupts_outside_held_code` (`held`) or under the process's own handler, waiting a
    moment after it where a held Ctrl-C may come (`held`, or `wait`: a handler that holds)."""
    hold = _common.interrupts_outside_held_code() if held else contextlib.nullcontext()
    try:
        with hold:
            _compose_with_ctrl_c_at(position)
            if held or wait:
                time.sleep(5)  # a held Ctrl-C comes in a moment, not at the block's end
    except KeyboardInterrupt:
        return "interrupted"
    except Exception as exc:  # what Hydra makes of it
        return f"{type(exc).__name__}: {exc}"
    return "not interrupted"


@pytest.mark.slow
def test_a_ctrl_c_anywhere_in_a_composition_is_a_keyboard_interrupt_and_breaks_nothing():
    """The CI run of 2026-12-22 caught a Ctrl-C that landed while Hydra composed a sweep's
    second point: it came out as a config error and exit 1. It is tried here at ~110 places
    spread over one composition (~158,000 calls into config code): OmegaConf spoils a
    KeyboardInterrupt raised in ~3% of them, in two phases that build nodes under
    `flag_override`, ~2,300 and ~1,750 calls long, so this stride lands in both."""
    reference = _common.compose_config("config", POINT)
    positions = _positions()
    unheld = next((p for p in positions if _outcome(p, held=False) != "interrupted"), None)
    assert unheld is not None, "Hydra no longer spoils a Ctrl-C: the hold may go"
    for position in positions:
        assert _outcome(position, held=True) == "interrupted", position
    assert _common.compose_config("config", POINT) == reference
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


class _StoreCalls:
    """A point's kinds of store calls on a real SQLite store: a write, a tag, a search, a read;
    each run with a Ctrl-C at a given call into SQL store code, and what came of it."""

    def __init__(self, db: Path) -> None:
        self.db = db
        self.client = tracking.connect(f"sqlite:///{db}")
        self.experiment_id = self.client.create_experiment("held")
        self.run_id = self.client.create_run(self.experiment_id).info.run_id
        self.runs = 0

    def run(self) -> None:
        self.runs += 1  # new metric rows each time (a repeated row is a constraint error)
        metrics = [Metric("m", 1.0, self.runs, step) for step in range(5)]
        self.client.log_batch(self.run_id, metrics=metrics)
        self.client.set_tag(self.run_id, "t", str(self.runs))
        self.client.search_runs([self.experiment_id], "attributes.status = 'RUNNING'")
        self.client.get_run(self.run_id)

    def calls(self) -> int:
        """The fewest calls into SQL store code of a `run`, in three after a first (the first
        ones open the pool and compile statements: later ones make fewer calls)."""
        self.run()
        counts = []
        for _ in range(3):
            counting = _ctrl_c_at_call(-1, _common._SQL_STORE_CODE)
            _traced(counting, self.run)
            counts.append(counting.calls)
        return min(counts)

    def locked(self) -> bool:
        con = sqlite3.connect(self.db, timeout=0, isolation_level=None)
        try:
            con.execute("BEGIN EXCLUSIVE")
            con.execute("ROLLBACK")
            return False
        except sqlite3.OperationalError as exc:
            assert "locked" in str(exc), exc
            return True
        finally:
            con.close()

    def outcome(self, position: int, held: bool) -> str:
        """What a Ctrl-C at `position` came out as: "interrupted", "locked" (interrupted, the
        store's file locked while the KeyboardInterrupt lives, as when the handler that marks
        the run KILLED or the sweep's summary uses the store inside its `except`), "lost" (no
        KeyboardInterrupt came) or the error the store turned it into."""
        gc.collect()  # a connection the previous interrupt left open (in a cycle) is closed
        hold = _common.interrupts_outside_held_code() if held else contextlib.nullcontext()
        try:
            with hold:
                _traced(_ctrl_c_at_call(position, _common._SQL_STORE_CODE), self.run)
        except KeyboardInterrupt:
            return "locked" if self.locked() else "interrupted"
        except Exception as exc:  # what the store made of it
            return f"{type(exc).__name__}: {exc}"
        return "lost"


@pytest.mark.slow
def test_a_ctrl_c_in_a_store_call_is_held_and_leaves_the_store_unlocked(tmp_path):
    """The CI run of 2026-12-24 caught a sweep still running 120 s after its Ctrl-C: the
    KeyboardInterrupt had landed inside an MLflow SQL store call, whose connection kept the
    SQLite file locked, and the sweep's summary waited on that lock to end its parent run.
    Of the ~8,700 calls into SQL store code of a write, a tag, a search and a read, every 23rd
    under Python's own handler: ~8% leave the file locked (29 of 380 on 2026-12-24), and now
    and then SQLAlchemy swallows the KeyboardInterrupt or MLflow makes an MlflowException of
    it. Held, a spread of places and the first ones found locked are each an interrupt with
    the file free."""
    store = _StoreCalls(tmp_path / "mlflow.db")
    calls = store.calls()
    locked = []
    for position in range(1, calls, 23):
        if store.outcome(position, held=False) == "locked":
            locked.append(position)
            if len(locked) == 3:
                break
    assert locked, "SQLAlchemy no longer leaves a lock behind: the store's hold may go"
    positions = sorted({*locked, *range(1, calls, calls // 40)})
    held = {p: store.outcome(p, held=True) for p in positions}
    assert {p: o for p, o in held.items() if o != "interrupted"} == {}
    assert not store.locked()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _in_a_worker(position: int) -> tuple[str, str]:
    """Run in a sweep's loky worker (which imported this module, and with it pipelines._common,
    to unpickle the call, as it imports the train command to unpickle its task): its Ctrl-C
    handler, and what a Ctrl-C at `position` of a composition under that handler came out as."""
    handler = type(signal.getsignal(signal.SIGINT)).__name__
    return handler, _outcome(position, held=False, wait=True)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_ctrl_c_while_a_sweeps_worker_composes_its_point_is_an_interrupt():
    """A sweep's worker composes its own point (the joblib launcher's `execute_job`); a Ctrl-C
    that OmegaConf spoiled there made the point a FAILED one with a config error. At a place
    where it is spoiled in this process, a loky worker holds it and gets the KeyboardInterrupt."""
    spoiled = next(p for p in _positions() if _outcome(p, held=False) != "interrupted")
    with Parallel(n_jobs=2, backend="loky") as parallel:  # n_jobs=1 would run it here
        handler, outcome = parallel([delayed(_in_a_worker)(spoiled)])[0]
    assert handler == "_OutsideHeldCode"
    assert outcome == "interrupted"


def test_only_a_sweeps_loky_worker_holds_ctrl_c_from_the_start():
    worker = ["/venv/bin/python", "-m", _common.LOKY_WORKER, "--process-name", "LokyProcess-1"]
    assert _common.in_loky_worker(worker)
    assert not _common.in_loky_worker(["python", "-m", "pipelines.train", "--multirun"])
    assert not _common.in_loky_worker(["python", "-m", "pytest", "-q"])
    # here, in pytest: Python's own
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_the_command_a_process_was_started_as():
    assert pipelines.command_name(["python", "-m", "pipelines.train", "seed=1"]) == "lcbench-train"
    assert pipelines.command_name(["py", "-X", "dev", "-m", "pipelines.report"]) == "lcbench-report"
    assert pipelines.command_name(["python", "/venv/bin/lcbench-reproduce", "jobs=2"]) == (
        "lcbench-reproduce"
    )
    for other in (
        ["python", "-m", "pytest", "-m", "pipelines.train"],
        ["python", "-m", "pipelines"],
        ["python", "-m", _common.LOKY_WORKER],
        ["python", "-c", "import pipelines"],
        ["python"],
    ):
        assert pipelines.command_name(other) is None, other


def _importing_torch(proc) -> bool:
    """Whether the process has loaded torch's library: it is in its imports, seconds before
    the command's `main` can start."""
    try:
        return "libtorch_cpu" in Path(f"/proc/{proc.pid}/maps").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_ctrl_c_while_a_command_imports_is_one_line_and_130(tmp_path, spawn):
    procs = []

    def spawned(*args, **kwargs):
        procs.append(spawn(*args, **kwargs))
        return procs[-1]

    args = ["pipelines.train", f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}", "env=smoke"]
    stdout, stderr = _ctrl_c_when(
        spawned, args, lambda: procs and _importing_torch(procs[0]), {}, 0.02
    )
    assert stderr == "lcbench-train: interrupted\n" and stdout == ""
    assert not (tmp_path / "mlflow.db").exists()


def test_a_command_interrupted_after_its_imports_says_so_in_one_line(capsys):
    @_common.command("lcbench-example")
    def main() -> None:
        assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler  # the hold's
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, lambda *_: None)  # as pipelines/__init__ leaves it
    try:
        with pytest.raises(SystemExit) as exit_:
            main()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
    assert exit_.value.code == 130
    assert capsys.readouterr().err == "lcbench-example: interrupted\n"


def test_a_ctrl_c_still_held_when_the_block_ends_is_raised_there(monkeypatch):
    monkeypatch.setattr(_common, "HELD_INTERRUPT_RETRY_S", 60)  # no second try in time
    composed = []
    with pytest.raises(KeyboardInterrupt):
        with _common.interrupts_outside_held_code():
            composed.append(_compose_with_ctrl_c_at(1))
    assert composed[0].method.name == "mobil"  # the composition was not cut short
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    timers = [t for t in threading.enumerate() if isinstance(t, threading.Timer)]
    assert not [t for t in timers if t.is_alive()], "a second try would come later"


def _running_point_runs(db) -> int:
    """How many of the store's point runs (not the sweep's parent) are RUNNING."""
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
            return con.execute(
                "select count(*) from runs where status = 'RUNNING' and run_uuid in"
                " (select run_uuid from tags where key = ? and value != ?)",
                (TAGS["stage"], SWEEP_STAGE),
            ).fetchone()[0]
    except sqlite3.OperationalError:  # not made yet, or MLflow is creating its tables
        return 0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ctrl_c_in_a_parallel_sweep_leaves_no_run_running(tmp_path, spawn):
    db = tmp_path / "mlflow.db"
    args = [
        "pipelines.train",
        "--multirun",
        "method=rules_only,mobil",
        "seed=0,1",
        "env=smoke",
        "test.episodes=40",
        "hydra.launcher.n_jobs=2",
        f"tracking.uri=sqlite:///{db}",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    ]
    stdout, stderr = _ctrl_c_when(spawn, args, lambda: _running_point_runs(db) >= 2)
    assert _running_point_runs(db) == 0  # (both workers drove one when it was pressed)
    # neither the workers' compositions nor the resource tracker at the end printed a warning
    assert "Warning" not in stdout + stderr, stderr[-3000:]
    client = tracking.connect(f"sqlite:///{db}")
    experiments = [e.experiment_id for e in client.search_experiments()]
    assert "KILLED" in {r.info.status for r in client.search_runs(experiments)}


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ctrl_c_in_reproduce_lets_its_sweep_record_it_and_exits_130(tmp_path, spawn):
    db = tmp_path / "mlflow.db"
    args = [
        "pipelines.reproduce",
        "experiments=[smoke_calibration]",
        "jobs=2",
        "report=false",
        f'archive_overrides=["dir={tmp_path / "runs"}"]',
        f'train_overrides=["hydra.sweep.dir={tmp_path / "sweep"}","test.episodes=10"]',
        f"timing_file={tmp_path / 'timing.json'}",
    ]
    uri = {"MLFLOW_TRACKING_URI": f"sqlite:///{db}"}
    stdout, stderr = _ctrl_c_when(spawn, args, lambda: _running_point_runs(db) >= 1, uri)
    assert "=== sweep smoke_calibration: interrupted after " in stdout
    assert "lcbench-train: sweep " in stderr  # the sweep said what finished: it was not killed
    told = [line for line in stderr.splitlines() if line.startswith("lcbench-reproduce: ")]
    assert told == [f"lcbench-reproduce: interrupted; {_common.RESUME_HINT}"]
    assert _running_point_runs(db) == 0
    assert not (tmp_path / "timing.json").exists()  # a timing is of a whole reproduce
