"""A hyperparameter search as a Hydra sweep, by Optuna directly (`hydra/sweeper=lcbench_optuna`).

Why not hydra-optuna-sweeper: its last release (1.3.0) requires optuna<3, and Optuna 2.10's
SQLite storage fails (an AssertionError in its schema check) with the SQLAlchemy 2.1 that
MLflow's alembic needs, so a study could not be kept to resume. This sweeper speaks the same
search-space syntax in `params` (`choice(...)` or `a,b`: categorical; `interval(a, b)`: uniform,
`int(interval(a, b))`: integers; `tag(log, ...)`: log scale; anything else: a fixed value) and
adds what lcbench needs:

- `grid`: one study per combination of these keys (`method: dqn,rule_dqn`), named
  `<study_name>-<values>`; their trials are launched together, round robin.
- The study is kept in `storage` (default: `optuna.db` beside an SQLite MLflow store) and a
  sweep run again continues it: `n_trials` counts the COMPLETE trials of every session, and a
  trial that was running when a sweep was killed is given again first (Optuna's queue), so its
  MLflow runs resume from their checkpoints instead of starting over.
- A trial is one job of the task (the train pipeline): it returns its runs, and the objective
  (`objective`, a test summary metric, mean over the job's validation seeds) is read back from
  MLflow by `lcbench.hpo`, which also tags the runs with the study and the trial number.

    python -m pipelines.train --multirun experiment=hpo_dqn
"""
# No `from __future__ import annotations`: Hydra imports plugins without registering the module,
# and dataclasses then cannot resolve string annotations.

import itertools
import logging
from dataclasses import dataclass
from pathlib import Path

import optuna
import yaml
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override, Transformer
from hydra.core.plugins import Plugins
from hydra.core.utils import JobStatus
from hydra.plugins.sweeper import Sweeper
from optuna.distributions import (
    BaseDistribution,
    CategoricalDistribution,
    FloatDistribution,
    IntDistribution,
)
from optuna.trial import TrialState

from lcbench import hpo, tracking

log = logging.getLogger(__name__)
RESULTS_FILE = "optimization_results.yaml"


@dataclass
class LcbenchOptunaConf:
    _target_: str = "hydra_plugins.lcbench_optuna.optuna_sweeper.OptunaSweeper"
    study_name: str | None = None  # None: the config's experiment_name
    storage: str | None = None  # None: optuna.db beside an SQLite MLflow store
    objective: str = "test/mean_return"  # a test run's summary metric
    direction: str = "maximize"
    n_trials: int = 20  # COMPLETE trials per study, over every session
    n_jobs: int = 2  # trials launched together (the launcher runs them in parallel)
    sampler_seed: int = 0
    n_startup_trials: int = 10  # TPE samples at random before it models
    grid: dict[str, str] | None = None  # one study per combination
    params: dict[str, str] | None = None  # the search space and fixed values
    seeds_per_job: int = 0  # ignored (pipelines.reproduce sets it): a trial is one job
    pool: list[str] | None = None  # ignored likewise: a trial's configuration is one


ConfigStore.instance().store(
    group="hydra/sweeper", name="lcbench_optuna", node=LcbenchOptunaConf, provider="lcbench"
)


def distribution(override: Override) -> BaseDistribution | None:
    """The Optuna distribution of a sweep override, None for a fixed value."""
    if override.is_choice_sweep():
        return CategoricalDistribution(list(override.sweep_iterator(Transformer.encode)))
    if override.is_interval_sweep():
        value = override.value()
        log_scale = "log" in value.tags
        if isinstance(value.start, int) and isinstance(value.end, int):
            return IntDistribution(value.start, value.end, log=log_scale)
        return FloatDistribution(float(value.start), float(value.end), log=log_scale)
    if override.is_sweep_override():
        raise ValueError(f"{override.input_line}: use choice(...) or interval(...) for Optuna")
    return None


def parse(overrides: list[str]) -> tuple[dict[str, BaseDistribution], dict[str, str]]:
    """Overrides in Hydra's syntax as (search space, fixed values)."""
    space, fixed = {}, {}
    for override in OverridesParser.create().parse_overrides(overrides):
        key = override.get_key_element()
        dist = distribution(override)
        if dist is None:
            fixed[key] = override.get_value_element_as_str()
        else:
            space[key] = dist
    return space, fixed


def suggest(trial: optuna.Trial, space: dict[str, BaseDistribution]) -> list[str]:
    """The trial's values of the search space, as overrides."""
    out = []
    for name, dist in space.items():
        if isinstance(dist, CategoricalDistribution):
            value = trial.suggest_categorical(name, dist.choices)
        elif isinstance(dist, IntDistribution):
            value = trial.suggest_int(name, dist.low, dist.high, log=dist.log)
        else:
            value = trial.suggest_float(name, dist.low, dist.high, log=dist.log)
        out.append(f"{name}={value!r}" if isinstance(value, float) else f"{name}={value}")
    return out


def grid_points(grid: dict[str, list[str]]) -> list[dict[str, str]]:
    keys = list(grid)
    return [dict(zip(keys, values, strict=True)) for values in itertools.product(*grid.values())]


class OptunaSweeper(Sweeper):
    def __init__(
        self,
        study_name: str | None,
        storage: str | None,
        objective: str,
        direction: str,
        n_trials: int,
        n_jobs: int,
        sampler_seed: int,
        n_startup_trials: int,
        grid: dict[str, str] | None = None,
        params: dict[str, str] | None = None,
        seeds_per_job: int = 0,
        pool: list[str] | None = None,
    ) -> None:
        if n_trials < 1 or n_jobs < 1:
            raise ValueError(f"hydra.sweeper: n_trials={n_trials}, n_jobs={n_jobs}: must be >= 1")
        if direction not in ("maximize", "minimize"):
            raise ValueError(f"hydra.sweeper.direction={direction}: maximize or minimize")
        self.study_name, self.storage, self.objective = study_name, storage, objective
        self.direction, self.n_trials, self.n_jobs = direction, n_trials, n_jobs
        self.sampler_seed, self.n_startup_trials = sampler_seed, n_startup_trials
        self.grid, self.params = dict(grid or {}), dict(params or {})
        self.job_idx = 0

    def setup(self, *, hydra_context, task_function, config) -> None:
        self.config = config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )
        self.uri = tracking.resolve_tracking_uri(config.tracking.uri)
        self.storage = self.storage or hpo.storage_next_to(self.uri)
        if self.storage is None:
            raise ValueError(
                f"hydra.sweeper.storage: the MLflow store {self.uri} is not an SQLite file, so "
                "there is no place beside it for the study; give an Optuna storage URL"
            )
        self.study_name = self.study_name or config.experiment_name

    def _split(self, arguments: list[str]):
        """(grid values per key, search space, fixed overrides): the command line's overrides
        after the config's, a grid key given there replacing that key's values."""
        grid = {k: str(v).split(",") for k, v in self.grid.items()}
        rest = [f"{k}={v}" for k, v in self.params.items()]
        for override in OverridesParser.create().parse_overrides(list(arguments)):
            key = override.get_key_element()
            if key in grid:
                grid[key] = list(override.sweep_string_iterator())
            else:
                rest.append(override.input_line)
        space, fixed = parse(rest)
        return grid, space, fixed

    def _study(self, point: dict[str, str]) -> optuna.Study:
        name = "-".join([self.study_name, *point.values()])
        sampler = optuna.samplers.TPESampler(
            seed=self.sampler_seed, n_startup_trials=self.n_startup_trials
        )
        study = optuna.create_study(
            study_name=name,
            storage=self.storage,
            sampler=sampler,
            direction=self.direction,
            load_if_exists=True,
        )
        study.set_user_attr("grid", point)
        study.set_user_attr("objective", self.objective)
        for stale in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            # a sweep killed mid-trial: give the same values again first (the runs resume)
            study.tell(stale.number, state=TrialState.FAIL)
            study.enqueue_trial(stale.params)
            log.info(
                "study %s: trial %d was interrupted; its values come again", name, stale.number
            )
        return study

    def sweep(self, arguments: list[str]) -> None:
        grid, space, fixed = self._split(arguments)
        points = grid_points(grid) if grid else [{}]
        studies = [(point, self._study(point)) for point in points]
        client = tracking.connect(self.uri)
        log.info(
            "Optuna studies %s in %s: %d trials each, objective %s (%s), search space %s",
            ", ".join(s.study_name for _, s in studies),
            self.storage,
            self.n_trials,
            self.objective,
            self.direction,
            ", ".join(space),
        )
        while True:
            todo = {s.study_name: self.n_trials - _complete(s) for _, s in studies}
            batch = []
            for point, study in itertools.cycle(studies):
                if len(batch) == self.n_jobs or not any(v > 0 for v in todo.values()):
                    break
                if todo[study.study_name] > 0:
                    todo[study.study_name] -= 1
                    trial = study.ask()
                    grid_part = [f"{k}={v}" for k, v in point.items()]
                    fixed_part = [f"{k}={v}" for k, v in fixed.items()]
                    batch.append((study, trial, [*fixed_part, *grid_part, *suggest(trial, space)]))
            if not batch:
                break
            returns = self.launcher.launch([b[2] for b in batch], initial_job_idx=self.job_idx)
            self.job_idx += len(returns)
            failed = []
            for (study, trial, _), ret in zip(batch, returns, strict=True):
                if not self._tell(client, study, trial, ret):
                    failed.append(ret)
            for ret in failed:
                if ret.status != JobStatus.COMPLETED:
                    _ = ret.return_value  # raises the job's error; the sweep summary names it
            if failed:
                raise RuntimeError(f"{len(failed)} trials could not be scored (see the log)")
        self._write_results([s for _, s in studies])

    def _tell(self, client, study: optuna.Study, trial: optuna.Trial, ret) -> bool:
        if ret.status != JobStatus.COMPLETED:
            study.tell(trial, state=TrialState.FAIL)
            log.error("study %s: trial %d failed", study.study_name, trial.number)
            return False
        try:
            value, runs = hpo.trial_objective(client, ret.return_value, self.objective)
        except ValueError as exc:
            study.tell(trial, state=TrialState.FAIL)
            log.error("study %s: trial %d not scored: %s", study.study_name, trial.number, exc)
            return False
        trial.set_user_attr("runs", runs)
        hpo.tag_trial(client, runs, study.study_name, trial.number)
        study.tell(trial, value)
        best = study.best_trial
        log.info(
            "study %s: trial %d %s: %s = %.4g (best %.4g, trial %d)",
            study.study_name,
            trial.number,
            " ".join(
                f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                for k, v in trial.params.items()
            ),
            self.objective,
            value,
            best.value,
            best.number,
        )
        return True

    def _write_results(self, studies: list[optuna.Study]) -> None:
        results = {}
        for study in studies:
            if _complete(study):
                best = study.best_trial
                results[study.study_name] = {
                    "best_trial": best.number,
                    "best_value": best.value,
                    "best_params": best.params,
                    "complete_trials": _complete(study),
                }
                log.info(
                    "study %s: best %s = %.4g with %s",
                    study.study_name,
                    self.objective,
                    best.value,
                    best.params,
                )
        out = Path(self.config.hydra.sweep.dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / RESULTS_FILE).write_text(yaml.safe_dump({"storage": self.storage, **results}))


def _complete(study: optuna.Study) -> int:
    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
