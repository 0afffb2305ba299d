"""`python -m pipelines.reproduce`: run the sweeps of every experiment, then the report.

Each experiment is `python -m pipelines.train --multirun experiment=<name>` with the chosen
launcher; the train pipeline skips points already FINISHED in MLflow and resumes interrupted
ones, so repeating the command only does what is missing. The stages talk through MLflow only.
Before the first stage and after each sweep it times a fixed update round (`machine_probe`, a
few seconds; `probe=false` skips it): this machine's speed drifts by a third between hours, so
the timing file keeps it beside each wall time.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import hydra
from omegaconf import OmegaConf

from lcbench.names import LEARNING_METHODS
from lcbench.report.build import ReportConfig
from pipelines._common import (
    CONF_DIR,
    EXIT_INTERRUPTED,
    RESUME_HINT,
    BadInput,
    command,
    compose_config,
    interrupts_outside_held_code,
    precheck,
    to_config,
)
from pipelines.archive import archive_dir
from pipelines.schema import ReproduceConfig

EXPERIMENTS = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
LAUNCHERS = sorted(p.stem for p in (CONF_DIR / "hydra" / "launcher").glob("*.yaml"))


def check(cfg: ReproduceConfig) -> None:
    """Refuse bad input with one line before any sweep starts."""
    unknown = [name for name in cfg.experiments if name not in EXPERIMENTS]
    if unknown or not cfg.experiments:
        bad = unknown[0] if unknown else "(none)"
        raise BadInput(f"experiments: unknown {bad!r}; allowed: {', '.join(EXPERIMENTS)}")
    if cfg.launcher not in LAUNCHERS:
        raise BadInput(f"launcher: unknown {cfg.launcher!r}; allowed: {', '.join(LAUNCHERS)}")
    if cfg.jobs < 1 and cfg.jobs != -1:
        raise BadInput(f"jobs: must be >= 1 or -1, got {cfg.jobs}")
    if cfg.seeds_per_job is not None and cfg.seeds_per_job < 0:
        raise BadInput(
            f"seeds_per_job: must be >= 0 (0: all seeds together), got {cfg.seeds_per_job}"
        )


def report_config(overrides: list[str]) -> ReportConfig:
    """The report stage's config as Hydra composes it from conf/report.yaml and `overrides`."""
    return OmegaConf.to_object(compose_config("report", overrides))


def archived(overrides: list[str]) -> Path:
    """The folder of committed results the import stage reads (absent before any is made)."""
    return archive_dir(OmegaConf.to_object(compose_config("archive", overrides)))


def typed(cfg) -> ReproduceConfig:
    reproduce_cfg: ReproduceConfig = OmegaConf.to_object(cfg)
    check(reproduce_cfg)
    return reproduce_cfg


def _sweep_shape(experiment: str, jobs: int) -> tuple[int, int, list[str], int]:
    """(seeds per configuration, configurations besides the method, the learning methods,
    parallel jobs) of an experiment's sweep."""
    cfg = compose_config("config", [f"experiment={experiment}"], hydra=True)
    params = dict(cfg.hydra.sweeper.params or {})
    seeds = len(str(params.get("seed", "0")).split(","))
    methods = [m.strip() for m in str(params.get("method", cfg.method.name)).split(",")]
    configs = 1
    for key, values in params.items():
        if key not in ("seed", "method"):
            configs *= len(str(values).split(","))
    cores = os.cpu_count() or 1 if jobs == -1 else jobs
    return seeds, configs, [m for m in methods if m in LEARNING_METHODS], cores


def seeds_per_job(experiment: str, jobs: int) -> int:
    """All seeds of a configuration in one job, unless that leaves fewer learning jobs than
    parallel jobs: then as many seeds per job as keeps every core busy."""
    seeds, configs, learning, cores = _sweep_shape(experiment, jobs)
    if not learning:
        return 0
    return max(1, min(seeds, math.ceil(seeds * configs * len(learning) / cores)))


# Agents of a pooled job at most, as far as measured to pay: K = 6 trained an agent-decision
# in 0.87x the CPU of K = 3; K = 10 against K = 5 was inconclusive, its pairs 0.63-1.06x
# (alternating training runs, 2026-12-25; README, Speed).
POOLED_AGENTS = 6


def pooled_methods(experiment: str, jobs: int, per_job: int | None = None) -> list[str]:
    """The learning methods whose runs of a configuration share one job: all of them where
    that makes jobs of at most POOLED_AGENTS agents that still keep every core busy, else
    none. `per_job`: seeds per job (0: all; None: `seeds_per_job`'s choice)."""
    seeds, configs, learning, cores = _sweep_shape(experiment, jobs)
    if per_job is None:
        per_job = seeds_per_job(experiment, jobs)
    per_job = min(per_job or seeds, seeds)
    if len(learning) < 2 or per_job * len(learning) > POOLED_AGENTS:
        return []
    if configs * math.ceil(seeds / per_job) < cores:
        return []
    return learning


def sweep_command(cfg: ReproduceConfig, experiment: str) -> list[str]:
    command = [sys.executable, "-m", "pipelines.train", "--multirun", f"experiment={experiment}"]
    command.append(f"hydra/launcher={cfg.launcher}")
    if cfg.launcher == "joblib":
        command.append(f"hydra.launcher.n_jobs={cfg.jobs}")
    per_job = cfg.seeds_per_job
    if per_job is None:
        per_job = seeds_per_job(experiment, cfg.jobs)
    command.append(f"hydra.sweeper.seeds_per_job={per_job}")
    if cfg.pool_methods is None:
        methods = pooled_methods(experiment, cfg.jobs, per_job)
    else:
        methods = list(LEARNING_METHODS) if cfg.pool_methods else []
    if methods:
        command.append(f"hydra.sweeper.pool=[{','.join(repr(f'method={m}') for m in methods)}]")
    return command + list(cfg.train_overrides)


def run_stage(name: str, command: list[str]) -> tuple[int, float]:
    """Run one stage as a child process; its exit code and wall time. A Ctrl-C reaches the
    stage too (one process group, as with make's recipes): it is left to record what it did
    and exit, where `subprocess.call` would SIGKILL it mid-way, then the Ctrl-C goes on."""
    print(f"\n=== {name}: {' '.join(command[1:])}", flush=True)
    start = time.perf_counter()
    stage = subprocess.Popen(command)
    try:
        code = stage.wait()
    except KeyboardInterrupt:
        while stage.poll() is None:
            try:
                stage.wait()
            except KeyboardInterrupt:  # pressed again: the stage got it too
                pass
        minutes = (time.perf_counter() - start) / 60
        print(f"=== {name}: interrupted after {minutes:.1f} min", flush=True)
        raise
    seconds = time.perf_counter() - start
    print(f"=== {name}: exit {code} after {seconds / 60:.1f} min", flush=True)
    return code, seconds


def machine_probe() -> float:
    """`update_round_probe` of the default run's learner, one thread (as a sweep's jobs)."""
    from lcbench.bench import update_round_probe

    return round(update_round_probe(to_config(compose_config("config", [])).agent), 3)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="reproduce")
def _hydra_main(raw) -> None:
    cfg = typed(raw)
    timings: dict[str, dict] = {}
    failed = []
    total_start = time.perf_counter()
    if cfg.probe:
        from lcbench.bench import PROBE_UNIT

        timings["probe"] = {"unit": PROBE_UNIT, "before_ms": machine_probe()}
        print(f"\n=== machine probe: {timings['probe']['before_ms']:.2f} ms", flush=True)
    if cfg.import_archive and not archived(cfg.archive_overrides).is_dir():
        print(f"\n=== import results: none yet ({archived(cfg.archive_overrides)} is absent)")
    elif cfg.import_archive:
        command = [sys.executable, "-m", "pipelines.archive", "action=import"]
        code, seconds = run_stage("import results", command + list(cfg.archive_overrides))
        timings["import"] = {"exit": code, "wall_s": round(seconds, 1)}
        if code != 0:
            failed.append("import")
    for experiment in cfg.experiments:
        code, seconds = run_stage(f"sweep {experiment}", sweep_command(cfg, experiment))
        timings[experiment] = {"exit": code, "wall_s": round(seconds, 1)}
        if cfg.probe:
            timings[experiment]["probe_after_ms"] = machine_probe()
        if code != 0:
            failed.append(experiment)
    if cfg.report:
        command = [sys.executable, "-m", "pipelines.report", *cfg.report_overrides]
        code, seconds = run_stage("report", command)
        timings["report"] = {"exit": code, "wall_s": round(seconds, 1)}
        if code != 0:
            failed.append("report")
    timings["total"] = {"wall_s": round(time.perf_counter() - total_start, 1)}
    out_dir = Path(report_config(cfg.report_overrides).out_dir)
    timing_file = Path(cfg.timing_file) if cfg.timing_file else out_dir / "reproduce_timing.json"
    timing_file.parent.mkdir(parents=True, exist_ok=True)
    timing_file.write_text(json.dumps(timings, indent=2) + "\n")
    print(f"\nwall time: {timings['total']['wall_s'] / 60:.1f} min ({timing_file})")
    for stage, info in timings.items():
        if stage not in ("total", "probe"):
            probe = (
                f"  probe after {info['probe_after_ms']:.2f} ms" if "probe_after_ms" in info else ""
            )
            print(f"  {stage:<16} {info['wall_s'] / 60:6.1f} min  exit {info['exit']}{probe}")
    if "probe" in timings:
        print(
            f"  probe before: {timings['probe']['before_ms']:.2f} ms ({timings['probe']['unit']})"
        )
    if failed:
        print(f"lcbench-reproduce: failed stages: {', '.join(failed)}", file=sys.stderr)
        sys.exit(1)


@command("lcbench-reproduce")
def main() -> None:
    try:
        with interrupts_outside_held_code():
            precheck(sys.argv[1:], "reproduce", typed)
            _hydra_main()
    except KeyboardInterrupt:
        print(f"lcbench-reproduce: interrupted; {RESUME_HINT}", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
