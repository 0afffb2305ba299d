"""lcbench's commands (`python -m pipelines.<name>`, or the `lcbench-<name>` scripts).

Importing the package first sets up what must hold before the commands' heavy imports
(torch, TorchRL, Hydra, MLflow: ~5-8 s), using nothing but the standard library:

- In a command's own process, a Ctrl-C during those imports ends it with one line
  ("lcbench-train: interrupted") and exit status 130, not a traceback from inside an import;
  nothing is recorded by then. The command's `main` puts Python's own handler back first thing
  (`pipelines._common.command`).
- In every process that imports a command (a sweep's loky workers too, whose composition of
  their point would print it), Hydra's warning that conf/hydra/launcher/*.yaml are validated
  against the plugins' schemas of the same name is ignored, and so is the resource tracker's
  "leaked semaphore objects" warning at the end of a sweep stopped by Ctrl-C (its tracker
  process removes those semaphores itself; the warning reaches it through the -W options
  that multiprocessing passes on to the processes it starts).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import warnings
from pathlib import Path

EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a command stopped by Ctrl-C
SCHEMA_WARNING = "(?s).*is validated against ConfigStore schema"
LEAKED_SEMAPHORES = "ignore:resource_tracker:UserWarning"


def main_module(argv: list[str] | None = None) -> str | None:
    """The module this interpreter runs as `python -m <module>`, from its original command
    line (`sys.orig_argv`), or None when it was started otherwise."""
    argv = sys.orig_argv if argv is None else argv
    if "-m" not in argv[1:]:
        return None
    module = argv[argv.index("-m", 1) + 1 :][:1]
    return module[0] if module else None


def command_name(argv: list[str] | None = None) -> str | None:
    """The lcbench command this interpreter was started as (`lcbench-train` for `python -m
    pipelines.train ...` or the `lcbench-train` script), from its original command line, or
    None (a test, a sweep's worker, an import from another program)."""
    argv = sys.orig_argv if argv is None else argv
    if "-m" in argv[1:]:
        module = main_module(argv) or ""
        if module.startswith("pipelines.") and module.count(".") == 1:
            return "lcbench-" + module.split(".")[1]
        return None
    script = Path(argv[1]).name if len(argv) > 1 else ""
    return script if script.startswith("lcbench-") else None


def quiet_schema_warning() -> None:
    """Ignore Hydra's warning about conf/hydra/launcher/*.yaml (complete configs named as the
    plugins' schemas). Idempotent; pytest resets warning filters, so callers repeat it."""
    warnings.filterwarnings("ignore", message=SCHEMA_WARNING)


def _interrupted_while_starting(name: str):
    def handler(signum, frame) -> None:
        sys.stderr.write(f"{name}: interrupted\n")
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED)  # mid-import, with nothing recorded: nothing to clean up

    return handler


def _set_up() -> None:
    quiet_schema_warning()
    if LEAKED_SEMAPHORES not in sys.warnoptions:  # read when the tracker process starts
        sys.warnoptions.append(LEAKED_SEMAPHORES)
    name = command_name()
    if name is not None and threading.current_thread() is threading.main_thread():
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _interrupted_while_starting(name))


_set_up()
