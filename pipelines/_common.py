"""What the train and evaluate entry points share: config checks, the store, one-line errors.

Every bad input (a config value, an unknown group option, an unreachable tracking store, a
missing checkpoint) ends the command with one line on stderr and exit status 2 before any
simulation starts; in a --multirun sweep the point fails with that line in its log and the
other points still run.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import JobReturn, JobStatus
from hydra.errors import HydraException
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

import pipelines.schema  # noqa: F401  (registers the structured configs)
from hydra_plugins.lcbench_sweeper.grouped_sweeper import PLAN_FILE
from lcbench import tracking
from lcbench.compat import failed_job_exception
from lcbench.config import Config, validate
from lcbench.errors import ConfigError
from lcbench.process import freeze_heap_at_exit
from pipelines import EXIT_INTERRUPTED, _sweep, main_module, quiet_schema_warning
from pipelines._sweep import STATUS_FILE


def _conf_dir() -> Path:
    """conf/ as the wheel ships it (pipelines/conf), else at the root of a source checkout."""
    packaged = Path(__file__).resolve().parent / "conf"
    return packaged if packaged.is_dir() else Path(__file__).resolve().parents[1] / "conf"


CONF_DIR = _conf_dir()
log = logging.getLogger("lcbench")
EXIT_BAD_INPUT = 2
EXIT_RUN_FAILED = 1


def quiet_dependencies() -> None:
    """Keep the dependencies' chatter out of the console and the logs (idempotent): INFO lines
    of TorchRL, MLflow and alembic, MLflow's artifact progress bars, and Hydra's warning that
    conf/hydra/launcher/*.yaml (complete configs named as the plugins' schemas) are validated
    against those schemas. TorchRL's own handler colours its lines (ANSI codes, into whatever
    file stdout is, e.g. a SLURM job's log): its warnings go through the job's handlers instead."""
    quiet_schema_warning()
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    for noisy in ("torchrl", "mlflow", "alembic"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    torchrl = logging.getLogger("torchrl")
    for handler in list(torchrl.handlers):
        torchrl.removeHandler(handler)
    torchrl.propagate = True
    # MLflow logs a store's SQL errors with their traceback before raising them; lcbench says
    # what went wrong in one line (lcbench.tracking.store), so these stay out of the console
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)


class BadInput(Exception):
    """A user error, reported as one line."""


class RunFailed(Exception):
    """A run of the job failed (its run is marked FAILED); one line, exit status 1."""


def one_line(exc: BaseException) -> str:
    """An error as one line: its message lines joined, Hydra's search-path noise dropped."""
    text = str(getattr(exc, "msg", None) or exc)
    lines = []
    for line in text.strip().splitlines():
        line = line.strip()
        if line.startswith(
            (
                "Config search path",
                "Set the environment",
                "full_key",
                "object_type",
                "reference_type",
            )
        ):
            break
        if line:
            lines.append(line)
    message = re.sub(r" To append to your config use \S+", "", " ".join(lines))
    message = message or type(exc).__name__
    key = getattr(exc, "full_key", None)
    if isinstance(exc, OmegaConfBaseException) and key and key not in message:
        message = f"{key}: {message}"
    if exc.__cause__ is not None and not isinstance(exc, ConfigError):
        message = f"{message}: {one_line(exc.__cause__)}"
    return message[:400]


def to_config(cfg: DictConfig) -> Config:
    """The composed config as the typed `Config` lcbench takes, validated."""
    return validate(OmegaConf.to_object(cfg))


def compose_config(config_name: str, overrides: list[str], hydra: bool = False) -> DictConfig:
    """`config_name` (a conf/ file or a registered schema) composed with `overrides`, inside a
    running Hydra app or outside one (`hydra`: with the hydra node)."""
    if GlobalHydra.instance().is_initialized():
        return compose(config_name, overrides=list(overrides), return_hydra_config=hydra)
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(config_name, overrides=list(overrides), return_hydra_config=hydra)


def precheck(
    argv: list[str], config_name: str, check: Callable[[DictConfig], object] = None
) -> None:
    """Compose `config_name` with the command line's overrides and check it before Hydra
    starts the job, so a typo, a bad group option or a bad value gives one line and exit
    status 2 instead of Hydra's multi-line report. `check` defaults to the run schema's."""
    quiet_dependencies()
    if any(a.startswith("-") for a in argv):
        return  # --multirun sweeps, --help, --cfg ...: Hydra handles them (and reports a point)
    overrides = [a for a in argv if not a.startswith(("hydra.", "hydra/", "+hydra", "~hydra"))]
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            (check or to_config)(compose(config_name, overrides=overrides))
    except (HydraException, OmegaConfBaseException, ConfigError, ValueError, BadInput) as exc:
        fail(exc)
    finally:
        GlobalHydra.instance().clear()


def _prog() -> str:
    prog = Path(sys.argv[0]).stem
    return prog if prog.startswith("lcbench") else f"lcbench-{prog}"


def fail(exc: BaseException) -> None:
    print(f"{_prog()}: error: {one_line(exc)}", file=sys.stderr)
    sys.exit(EXIT_BAD_INPUT)


def run_job(task: Callable[[Config, dict], object], cfg: DictConfig) -> object:
    """Run one job; bad input is one line (and, in a sweep, an exception for Hydra to record)."""
    quiet_dependencies()
    multirun = HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    _sweep.plain_log_files(logging.WARNING if multirun else None)
    try:
        config = to_config(cfg)
        choices = HydraConfig.get().runtime.choices if HydraConfig.initialized() else {}
        if not multirun:
            return task(config, dict(choices))
        result = task(_sweep.in_sweep(config), dict(choices))
        log.info("point result: %s", json.dumps(result, default=str))  # the job's log only
        return result
    except (ConfigError, tracking.TrackingError, BadInput, OmegaConfBaseException) as exc:
        message = one_line(exc)
        if isinstance(exc, tracking.TrackingLost) and "rerun" not in message:
            message += "; what is stored is kept: rerun the same command once it answers"
        if multirun:
            kind = "tracking" if isinstance(exc, tracking.TrackingError) else "bad input"
            log.error("%s: %s", kind, message)
            raise BadInput(f"{kind}: {message}") from None
        fail(BadInput(message))
    except RunFailed as exc:
        log.error("run failed: %s", exc)
        if multirun:
            raise
        print(f"{_prog()}: failed: {exc}", file=sys.stderr)
        sys.exit(EXIT_RUN_FAILED)


def open_store(cfg: Config):
    """(client, experiment id, uri) for the configured store; TrackingError if unusable."""
    uri = tracking.resolve_tracking_uri(cfg.tracking.uri)
    client = tracking.connect(uri)
    return client, tracking.ensure_experiment(client, cfg.tracking.experiment, uri), uri


class PrepareTracking(Callback):
    """Before a sweep's jobs start, create the store's schema and the experiment once, so
    parallel jobs do not race to create them, open the sweep's parent run and start its
    progress lines; each job records when it starts and how it ended for those and for
    `sweep_summary` (Hydra stops at the first failed point and never calls on_multirun_end)."""

    # set in the process that launches the sweep
    sweep_dir: Path | None = None
    parent: _sweep.SweepRun | None = None
    progress: _sweep.Progress | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        uri = tracking.resolve_tracking_uri(config.tracking.uri)
        try:
            experiment_id = tracking.prepare_store(uri, config.tracking.experiment)
            parent = _sweep.open_parent(config, uri, experiment_id)
        except tracking.TrackingError as exc:
            fail(exc)
        log.info(
            "tracking store ready before the jobs start: %s, experiment %r (id %s)",
            uri,
            config.tracking.experiment,
            experiment_id,
        )
        log.info("sweep run %s (%s)", parent.run_id, "resumed" if parent.resumed else "new")
        sweep_dir = Path(config.hydra.sweep.dir).resolve()
        for stale in sweep_dir.rglob(STATUS_FILE):  # a sweep repeated into the same directory
            stale.unlink()
        (sweep_dir / PLAN_FILE).unlink(missing_ok=True)  # lcbench's sweeper writes it anew
        PrepareTracking.sweep_dir = sweep_dir
        PrepareTracking.parent = parent
        swept = _sweep.swept_keys(_sweep.sweep_overrides(config))
        PrepareTracking.progress = _sweep.Progress(sweep_dir, swept).start()

    def on_job_start(self, config: DictConfig, **kwargs) -> None:
        hydra_cfg = HydraConfig.get()
        if hydra_cfg.mode != RunMode.MULTIRUN:
            return
        self.started = time.time()
        _sweep.write_record(Path(hydra_cfg.runtime.output_dir), self._record(config))

    def _record(self, config: DictConfig) -> dict:
        hydra_cfg = HydraConfig.get()
        output_dir = Path(hydra_cfg.runtime.output_dir)
        return {
            "num": hydra_cfg.job.num,
            "point": hydra_cfg.job.override_dirname or "(no overrides)",
            "status": "RUNNING",
            "started": self.started,
            "log": str(output_dir / f"{hydra_cfg.job.name}.log"),
            **_sweep.job_labels(config),
        }

    def on_job_end(self, config: DictConfig, job_return: JobReturn, **kwargs) -> None:
        hydra_cfg = HydraConfig.get()
        if hydra_cfg.mode != RunMode.MULTIRUN:
            return
        self.started = getattr(self, "started", time.time())
        record = self._record(config)
        record["status"] = job_return.status.name
        record["seconds"] = time.time() - self.started
        if job_return.status == JobStatus.FAILED:
            exc = failed_job_exception(job_return)
            known = isinstance(exc, (BadInput, RunFailed))
            record["error"] = one_line(exc) if known else repr(exc)[:400]
        elif isinstance(job_return.return_value, dict):
            record["result"] = job_return.return_value.get("point")
        _sweep.write_record(Path(hydra_cfg.runtime.output_dir), record)


# Modules that turn an exception raised inside them into a config error, or leave a node
# half-built for the next composition: Hydra's config loading and OmegaConf (and the parsers
# under them). A Ctrl-C is held while one of these is running.
_CONFIG_CODE = (
    "omegaconf",
    "yaml",
    "antlr4",
    "hydra._internal.config",
    "hydra._internal.defaults_list",
    "hydra._internal.grammar",
    "hydra._internal.core_plugins.file_config_source",
    "hydra._internal.core_plugins.importlib_resources_config_source",
    "hydra._internal.core_plugins.structured_config_source",
    "hydra.core.config_store",
    "hydra.core.default_element",
    "hydra.core.hydra_config",
    "hydra.core.override_parser",
)
# MLflow's SQL store and the SQLAlchemy under it: a KeyboardInterrupt raised inside one of its
# calls (~8% of the places in a write or a search) can leave that call's SQLite connection
# holding the file's lock for as long as the exception lives, and the handler that then marks
# the run KILLED, or the sweep's summary that ends its parent run, waits on that lock (20 s
# per try, minutes in all). A Ctrl-C is held until the store call returns. Not the HTTP
# store: a Ctrl-C while it retries an unreachable server stops it at once.
_SQL_STORE_CODE = (
    "sqlalchemy",
    "alembic",
    "mlflow.store.db",
    "mlflow.store.tracking.sqlalchemy_store",
    "mlflow.store.model_registry.sqlalchemy_store",
)
_HELD_CODE = _CONFIG_CODE + _SQL_STORE_CODE
HELD_INTERRUPT_RETRY_S = 0.02  # how soon a held Ctrl-C is tried again


def in_held_code(frame) -> bool:
    """Whether `frame` or a frame it was called from runs config code or SQL store code."""
    while frame is not None:
        if frame.f_globals.get("__name__", "").startswith(_HELD_CODE):
            return True
        frame = frame.f_back
    return False


class _OutsideHeldCode:
    """The SIGINT handler: KeyboardInterrupt at once, or a moment later when the signal lands
    in config or SQL store code (tried again from a timer thread until that code returned)."""

    def __init__(self) -> None:
        self.held = False
        self.timer: threading.Timer | None = None

    def __call__(self, signum, frame) -> None:
        if not in_held_code(frame):
            self.held = False
            raise KeyboardInterrupt
        self.held = True
        if self.timer is None:
            self.timer = threading.Timer(HELD_INTERRUPT_RETRY_S, self._retry)
            self.timer.daemon = True
            self.timer.start()

    def _retry(self) -> None:
        self.timer = None
        signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)  # wakes a sleep too

    def stop(self) -> None:
        timer, self.timer = self.timer, None
        if timer is not None:
            timer.cancel()
            timer.join()


@contextmanager
def interrupts_outside_held_code() -> Iterator[None]:
    """Ctrl-C raises KeyboardInterrupt only outside Hydra's config loading, OmegaConf and the
    SQL store (`_HELD_CODE`). One that lands while Hydra composes a sweep's next point comes
    out of them as a config error ("'NoneType' object has no attribute
    '_invalidate_flags_cache'", exit 1, not 130) and can break their caches for the
    compositions after it; one inside a store call can leave the SQLite file locked. It is
    held until that code has returned. A Ctrl-C still held when the block ends is raised
    there."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handler = _OutsideHeldCode()
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:  # the caller's handler first: a second try that fires now is its to raise
        signal.signal(signal.SIGINT, previous or signal.default_int_handler)
        handler.stop()
    if handler.held:
        raise KeyboardInterrupt


RESUME_HINT = "rerun the same command: finished runs are skipped, interrupted ones resume"


def command(prog: str) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """A command's `main`: Python's own Ctrl-C handler back in place of the one that ended the
    command quietly while it was importing (`pipelines/__init__.py`), Ctrl-C held while config
    or SQL store code runs, and a Ctrl-C that nothing inside handled ends it with one line
    ("<prog>: interrupted") and exit status 130 instead of a traceback."""

    def wrap(main: Callable[..., None]) -> Callable[..., None]:
        @functools.wraps(main)
        def wrapped(*args, **kwargs) -> None:
            freeze_heap_at_exit()
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.default_int_handler)
            try:
                with interrupts_outside_held_code():
                    main(*args, **kwargs)
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                sys.exit(EXIT_INTERRUPTED)

        return wrapped

    return wrap


def in_loky_worker(argv: list[str] | None = None) -> bool:
    """Whether this process is one of a sweep's loky workers (Hydra's joblib launcher)."""
    return main_module(argv) == LOKY_WORKER


LOKY_WORKER = "joblib.externals.loky.backend.popen_loky_posix"


def hold_interrupts_in_worker() -> None:
    """In a sweep's loky worker, hold a Ctrl-C (the terminal sends it to every process of the
    sweep) while config or SQL store code runs, as `interrupts_outside_held_code` does in the
    command's process: the worker composes its point itself (the launcher's `execute_job`), and a
    KeyboardInterrupt that OmegaConf turns into a config error there made the point a failed
    one ("FAILED" in its status record, with that error) instead of an interrupted one. Set
    when the worker imports this module to unpickle its task, before it composes."""
    if not in_loky_worker() or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _OutsideHeldCode())


hold_interrupts_in_worker()


def sweep_summary(prog: str, interrupted: bool = False) -> int:
    """Print which points of the sweep this process launched finished and which failed (with
    the one-line reason and the point's log); the number failed, 0 when no sweep ran. After a
    Ctrl-C (`interrupted`) it says so, and which points had finished by then."""
    sweep_dir = PrepareTracking.sweep_dir
    if sweep_dir is None:
        return 0
    if PrepareTracking.progress is not None:  # the last points' lines before the summary
        PrepareTracking.progress.stop()
    records = [r for r in _sweep.read_records(sweep_dir) if r["status"] != "RUNNING"]
    if PrepareTracking.parent is not None:
        _sweep.close_parent(PrepareTracking.parent, records, interrupted)
    failed = [r for r in records if r["status"] != "COMPLETED"]
    out = sys.stderr if failed or interrupted else sys.stdout
    if interrupted:
        done = [f"#{r['num']} {r['point']}" for r in records if r["status"] == "COMPLETED"]
        told = (
            f"interrupted; {len(done)} point{'' if len(done) == 1 else 's'} finished before it"
            f"{': ' + ', '.join(done) if done else ''}; the others did not finish"
            f" ({RESUME_HINT})"
        )
    else:
        told = (
            f"{len(failed)} of {len(records)} points failed"
            if failed
            else f"all {len(records)} points finished"
        )
    print(f"{prog}: sweep {sweep_dir}: {told}", file=out)
    for r in failed:
        reason = r.get("error", r["status"])
        print(f"  failed #{r['num']} {r['point']}: {reason} (log: {r['log']})", file=out)
    out.flush()
    return len(failed)


@contextmanager
def summarized_sweep(prog: str) -> Iterator[None]:
    """Around a Hydra entry point: the sweep's summary at the end, and a non-zero exit if any
    point failed (Hydra exits 1 already when it saw the failure; this also covers the rest).
    A Ctrl-C inside it is held while config or SQL store code runs
    (`interrupts_outside_held_code`)."""
    try:
        with interrupts_outside_held_code():
            yield
    except KeyboardInterrupt:  # Ctrl-C: what finished, then exit 130 without a traceback
        if PrepareTracking.sweep_dir is None:
            print(f"{prog}: interrupted", file=sys.stderr)
        else:
            sweep_summary(prog, interrupted=True)
        sys.exit(EXIT_INTERRUPTED)
    except BaseException:
        sweep_summary(prog)
        raise
    else:
        if sweep_summary(prog):
            sys.exit(1)
    finally:
        PrepareTracking.sweep_dir = PrepareTracking.parent = PrepareTracking.progress = None
