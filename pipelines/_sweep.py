"""A sweep as its launching process and its jobs see it: the parent run, the jobs' records, and
one console line per finished point with the sweep's progress and an ETA.

Each job keeps a record (`STATUS_FILE`) in its output directory: written when it starts
(status RUNNING) and again when it ends (COMPLETED or FAILED, with what it did). The launching
process reads them: a thread prints a line per point as it finishes, and at the end the counts
go to the sweep's parent run (lcbench.tracking.sweep). Records and the parent's id pass through
the sweep directory because that is what every launcher shares with its jobs (joblib's
processes, submitit's local or SLURM jobs).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import sys
import threading
import time
from pathlib import Path
from statistics import mean

from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, OmegaConf

from hydra_plugins.lcbench_sweeper.grouped_sweeper import PLAN_FILE
from lcbench import tracking
from lcbench.config import Config
from lcbench.errors import first_line
from lcbench.names import LEARNING_METHODS, MEAN_LANE_CHANGES, MEAN_SPEED, METHODS, SAFETY_RATE
from lcbench.tracking.sweep import SweepRun, open_sweep_run, sweep_params

log = logging.getLogger("lcbench")
STATUS_FILE = ".lcbench_status.json"  # in each sweep job's output dir
SWEEP_FILE = ".lcbench_sweep.json"  # in the sweep dir: the parent run's id, for the jobs
LINE_KEYS = (MEAN_SPEED, MEAN_LANE_CHANGES, SAFETY_RATE)  # what a point's line says of its tests
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


# ----------------------------------------------------------------------------- the parent run
def sweep_overrides(config: DictConfig) -> list[str]:
    """What the sweep sweeps: its experiment's sweeper params, then the command line's."""
    params = OmegaConf.select(config, "hydra.sweeper.params") or {}
    return [f"{k}={v}" for k, v in params.items()] + list(config.hydra.overrides.task)


def open_parent(config: DictConfig, uri: str, experiment_id: str) -> SweepRun:
    """The sweep's parent run (found again or new), its id left in the sweep dir for the jobs."""
    client = tracking.connect(uri)
    parent = open_sweep_run(
        client,
        experiment_id,
        entry=config.hydra.job.name,
        experiment_name=config.experiment_name,
        params=sweep_params(sweep_overrides(config)),
    )
    sweep_dir = Path(config.hydra.sweep.dir)
    sweep_dir.mkdir(parents=True, exist_ok=True)
    _write_json(sweep_dir / SWEEP_FILE, {"parent_run_id": parent.run_id})
    return parent


def close_parent(parent: SweepRun, records: list[dict], interrupted: bool) -> None:
    """The session's counts into the parent run, and its status: KILLED after a Ctrl-C (and
    so are the points' runs its stopped workers left RUNNING), FAILED if a point failed, else
    FINISHED. The store failing here is said, not raised: the points' runs are what matters."""
    counts = {"points": len(records), "finished": 0, "skipped": 0, "failed": 0}
    for record in records:
        counts[outcome(record)] += 1
    status = "KILLED" if interrupted else "FAILED" if counts["failed"] else "FINISHED"
    try:
        if interrupted:
            abandoned = parent.mark_abandoned_points()
            if abandoned:
                log.info("%d runs of stopped workers marked KILLED", len(abandoned))
        parent.finish(counts, status)
    except Exception as exc:
        log.warning("sweep run %s not closed: %s", parent.run_id, first_line(exc))


def in_sweep(config: Config) -> Config:
    """A sweep job's config: its runs children of the sweep's run, no progress bars (parallel
    jobs would draw over each other; the sweep prints a line per point instead)."""
    sweep_file = Path(HydraConfig.get().sweep.dir) / SWEEP_FILE
    try:
        parent = json.loads(sweep_file.read_text())["parent_run_id"]
    except (OSError, ValueError, KeyError):
        parent = config.tracking.parent_run_id
    track = dataclasses.replace(config.tracking, parent_run_id=parent)
    return dataclasses.replace(config, progress=False, tracking=track)


class PlainText(logging.Filter):
    """Drops ANSI colour codes from what a handler writes (a log file stays plain text)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "\x1b[" in message:
            record.msg, record.args = ANSI.sub("", message), None
        return True


def plain_log_files(console_level: int | None = None) -> None:
    """Keep the job's log files free of colour codes; in a sweep, the console (where parallel
    jobs would interleave) only gets warnings and errors (`console_level`)."""
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            if not any(isinstance(f, PlainText) for f in handler.filters):
                handler.addFilter(PlainText())
        elif isinstance(handler, logging.StreamHandler) and console_level is not None:
            handler.setLevel(console_level)


# ----------------------------------------------------------------------------- a job's record
def point_result(statuses: list[str], summaries: list[dict]) -> dict:
    """What a point's line says: whether it ran anything or found every run finished
    (skipped), and the mean over its test runs of the line's test summaries."""
    result: dict = {"ran": any(s == "finished" for s in statuses), "tests": len(summaries)}
    for key in LINE_KEYS:
        values = [s[key] for s in summaries if s.get(key) is not None]
        if values:
            result[key] = mean(values)
    return result


def job_labels(config: DictConfig) -> dict:
    """The labels of a job's line: method, reward, seeds, and its overrides."""
    try:
        seeds = list(config.seeds) or [config.seed]
        labels = {"method": config.method.name, "reward": config.env.reward, "seeds": seeds}
        for member in config.get("pool") or []:  # a pooled job: method=dqn+rule_dqn
            key, _, value = member.partition("=")
            if key in labels:
                labels[key] = f"{labels[key]}+{value}"
    except Exception:  # a point whose config is bad: its line says why it failed
        labels = {}
    return {**labels, "overrides": list(config.hydra.overrides.task)}


def write_record(output_dir: Path, record: dict) -> None:
    output_dir.mkdir(parents=True, exist_ok=True)
    _write_json(output_dir / STATUS_FILE, record)


def _write_json(path: Path, value: dict) -> None:
    """Whole or not at all: a reader polling the file never sees half of it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps(value) + "\n")
    os.replace(tmp, path)


def read_records(sweep_dir: Path) -> list[dict]:
    """Every job's record under the sweep dir, by job number."""
    records = []
    for path in sweep_dir.rglob(STATUS_FILE):
        try:
            records.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    return sorted(records, key=lambda r: r["num"])


def outcome(record: dict) -> str:
    """finished, skipped (every run found finished) or failed."""
    if record["status"] != "COMPLETED":
        return "failed"
    return "finished" if (record.get("result") or {}).get("ran", True) else "skipped"


# ----------------------------------------------------------------------------- progress lines
def swept_keys(overrides: list[str]) -> set[str]:
    """The keys the sweep varies (`a=1,2`, `range(...)`, `choice(...)`), for the lines' labels."""
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception:
        return set()
    return {o.get_key_element() for o in parsed if o.is_sweep_override()}


def label(record: dict, swept: set[str]) -> str:
    """`rule_dqn reward=paper seed=3`, and every other swept key of the point."""
    if "method" not in record:
        return record.get("point", f"#{record['num']}")
    seeds = record["seeds"]
    seed = f"seed={seeds[0]}" if len(seeds) == 1 else f"seeds={','.join(map(str, seeds))}"
    parts = [record["method"], f"reward={record['reward']}", seed]
    for override in record.get("overrides", []):
        key = override.partition("=")[0]
        if key in swept and key not in ("method", "reward", "seed", "seeds"):
            parts.append(override)
    return " ".join(parts)


def duration(seconds: float) -> str:
    """`6.4 min`, `25 min`, `1 h 12 min`."""
    minutes = seconds / 60
    if minutes < 10:
        return f"{minutes:.1f} min"
    if minutes < 59.5:
        return f"{minutes:.0f} min"
    whole = round(minutes)
    return f"{whole // 60} h {whole % 60} min"


def what_it_did(record: dict) -> str:
    """`43.1 MPH, 20.7 lane changes, safety 1.00, 6.4 min`, or why it failed."""
    if record["status"] != "COMPLETED":
        return f"FAILED: {record.get('error', record['status'])} (log: {record['log']})"
    result = record.get("result") or {}
    members = result.get("members")
    if members:  # a pooled job: each configuration's tests apart
        said = [f"{m['label']} {_tests(m)}" for m in members if _tests(m)]
        parts = ["; ".join(said)] if said else []
    else:
        parts = [_tests(result)] if _tests(result) else []
    if not result.get("tests") and result.get("ran", True):
        parts.append("trained (no test)")
    if result.get("copied"):
        parts.append(f"{result['copied']} train runs copied (same rewards as finished ones)")
    if outcome(record) == "skipped":
        parts.append("skipped (finished before)")
    else:
        parts.append(duration(record.get("seconds") or 0.0))
    return ", ".join(parts)


def _tests(result: dict) -> str:
    """`43.1 MPH, 20.7 lane changes, safety 1.00` of a point's (or configuration's) tests."""
    parts = []
    if MEAN_SPEED in result:
        parts.append(f"{result[MEAN_SPEED]:.1f} MPH")
    if MEAN_LANE_CHANGES in result:
        parts.append(f"{result[MEAN_LANE_CHANGES]:.1f} lane changes")
    if SAFETY_RATE in result:
        parts.append(f"safety {result[SAFETY_RATE]:.2f}")
    return ", ".join(parts)


def kind(overrides: list[str]) -> str:
    """Points of one kind (the same method, pooled with the same others) are expected to take
    about as long."""
    method = next((o.partition("=")[2] for o in overrides if o.startswith("method=")), "")
    pool = next((o for o in overrides if o.startswith("pool=")), "")
    return f"{method} {pool}" if pool else method


def eta_seconds(
    records: list[dict],
    plan: list[list[str]] | None,
    now: float,
    expected_cpu_s: list[float] | None = None,
) -> float | None:
    """Seconds until the sweep ends, from the points measured so far, the running ones less
    what they have run, shared among as many jobs as have run at once (but no less than the
    longest of them). None before any point has been measured, or without the sweeper's plan.

    With the sweeper's estimate of each point's CPU (`expected_cpu_s`, lcbench.cost), a point
    still to run is expected to take its estimate times the measured points' seconds per
    estimated second (those of its kind, else all): one kind's points can differ much (the
    published code's network against the paper's, pooled the same way). Without estimates,
    the mean time of the measured points of its kind, else of those that learn as it does or
    not (a baseline only tests: where none was measured yet, the shortest measured point
    stands in for it, not a training run)."""
    if plan is None:
        return None
    estimates = expected_cpu_s if expected_cpu_s and len(expected_cpu_s) == len(plan) else None
    measured: dict[str, list[float]] = {}
    per_estimate: dict[str, list[float]] = {}
    for r in records:
        copied = (r.get("result") or {}).get("copied")
        if r["num"] < len(plan) and outcome(r) == "finished" and r.get("seconds") and not copied:
            measured.setdefault(kind(plan[r["num"]]), []).append(r["seconds"])
            if estimates and estimates[r["num"]] > 0:
                ratio = r["seconds"] / estimates[r["num"]]
                per_estimate.setdefault(kind(plan[r["num"]]), []).append(ratio)
    if not measured:
        return None

    def learns(method: str) -> bool:  # a point without a method override: as a learner
        return method in LEARNING_METHODS or method not in METHODS

    def expected(num: int) -> float:
        method = kind(plan[num])
        if per_estimate:
            ratios = per_estimate.get(method) or [x for xs in per_estimate.values() for x in xs]
            return mean(ratios) * estimates[num]
        if method in measured:
            return mean(measured[method])
        alike = [s for m, times in measured.items() if learns(m) == learns(method) for s in times]
        if alike:
            return mean(alike)
        every = [s for times in measured.values() for s in times]
        return mean(every) if learns(method) else min(every)

    seen = {r["num"] for r in records}
    running = [r for r in records if r["status"] == "RUNNING" and r["num"] < len(plan)]
    left = [max(expected(r["num"]) - (now - r["started"]), 0.0) for r in running]
    left += [expected(num) for num in range(len(plan)) if num not in seen]
    if not left:
        return 0.0
    return max(sum(left) / concurrency(records, now), max(left))


def concurrency(records: list[dict], now: float) -> int:
    """The most jobs that have run at the same time so far (at least 1)."""
    events = []
    for r in records:
        if r.get("started") is None:
            continue
        end = now if r["status"] == "RUNNING" else r["started"] + (r.get("seconds") or 0.0)
        events += [(r["started"], 1), (end, -1)]
    busy = peak = 0
    for _, step in sorted(events, key=lambda e: (e[0], e[1])):  # an end before a start at a tie
        busy += step
        peak = max(peak, busy)
    return max(1, peak)


class Progress:
    """Prints a line per point of the sweep as it finishes, e.g.
    `[12/40] rule_dqn reward=paper seed=3: 43.1 MPH, 20.7 lane changes, safety 1.00, 6.4 min |
    ETA 1 h 12 min`, from the jobs' records in the sweep dir (polled by a daemon thread)."""

    def __init__(self, sweep_dir: Path, swept: set[str], every: float = 1.0, out=None) -> None:
        self.sweep_dir = sweep_dir
        self.swept = swept
        self.every = every
        self.out = out
        self.done: set[int] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def plan(self) -> tuple[list[list[str]] | None, list[float] | None]:
        """The sweep's jobs as lcbench's sweeper wrote them, and each one's expected CPU
        seconds (None with another sweeper; no estimates where a job did not compose)."""
        try:
            written = json.loads((self.sweep_dir / PLAN_FILE).read_text())
            return written["jobs"], written.get("expected_cpu_s")
        except (OSError, ValueError, KeyError):
            return None, None

    def poll(self) -> list[str]:
        """Print (and return) the lines of the points finished since the last poll."""
        records = read_records(self.sweep_dir)
        plan, expected = self.plan()
        total = f"/{len(plan)}" if plan else ""
        lines = []
        for record in records:
            if record["status"] == "RUNNING" or record["num"] in self.done:
                continue
            self.done.add(record["num"])
            line = f"[{len(self.done)}{total}] {label(record, self.swept)}: {what_it_did(record)}"
            eta = eta_seconds(records, plan, time.time(), expected)
            if eta is not None and plan and len(self.done) < len(plan):
                line += f" | ETA {duration(eta)}"
            lines.append(line)
        out = self.out or sys.stdout
        for line in lines:
            print(line, file=out, flush=True)
        return lines

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            try:
                self.poll()
            except Exception as exc:  # a line missed now is printed at the next poll or at stop
                log.debug("sweep progress: %s", exc)

    def start(self) -> Progress:
        self._thread = threading.Thread(target=self._run, name="lcbench-progress", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop polling, after printing what finished meanwhile."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.poll()
