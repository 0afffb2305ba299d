"""Hydra's basic sweeper, with the seeds of a configuration grouped into jobs.

`hydra/sweeper=lcbench` (lcbench's default) sweeps exactly as the basic sweeper does, then
merges the points that differ only in `seed` into jobs of `seeds_per_job` seeds each
(0: all of them): such a job gets `seed=<its first>` and `seeds=[...]`, and lcbench trains those
seeds together in one process, each as its own MLflow run with results that do not depend on
the grouping. With `seeds_per_job=1` (the default) every point is its own job, as with the
basic sweeper.

`pool` (overrides such as `method=dqn` and `method=rule_dqn`) also merges the points that
differ only in which of those overrides they carry (and in seed), when their seeds are the
same: the job carries the first one's and `pool=['method=rule_dqn']`, and its seeds train
for every one of them in one process (K = seeds x configurations; lcbench refuses
configurations that cannot share a learner and a road, `lcbench.config.pool_mismatch`).

    python -m pipelines.train --multirun experiment=paper_table hydra.sweeper.seeds_per_job=5

The jobs then run longest first, by the CPU each is expected to take (`lcbench.cost`, from
each job's composed config): the launcher hands jobs to free workers in order, so the short
ones fill the cores at the end instead of a long one starting last and running alone. Jobs
expected to cost the same keep their order; if a job's config does not compose or validate,
the sweep keeps Hydra's order (and that point fails alone when it runs, as it would anyway).
"""

# No `from __future__ import annotations`: Hydra imports plugins without registering the module,
# and dataclasses then cannot resolve string annotations.

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import DictConfig, open_dict, read_write
from omegaconf.errors import OmegaConfBaseException

from lcbench.cost import expected_cpu_s

log = logging.getLogger(__name__)


@dataclass
class LcbenchSweeperConf:
    _target_: str = "hydra_plugins.lcbench_sweeper.grouped_sweeper.GroupedSweeper"
    max_batch_size: int | None = None
    params: dict[str, str] | None = None
    seeds_per_job: int = 1  # 0: every seed of a configuration in one job
    pool: list[str] | None = None  # overrides whose configurations share jobs (see above)


ConfigStore.instance().store(
    group="hydra/sweeper", name="lcbench", node=LcbenchSweeperConf, provider="lcbench"
)
# The sweep's jobs (their overrides, by job number), written into the sweep dir before any is
# launched: the sweep's progress lines count and time the points against it (pipelines/_sweep.py).
PLAN_FILE = ".lcbench_plan.json"


def group_seeds(
    jobs: list[list[str]], seeds_per_job: int, pool: list[str] | None = None
) -> list[list[str]]:
    """Merge jobs that differ only in their `seed=` override into jobs of `seeds_per_job`
    seeds (0: all), in the order the jobs came, and, with `pool`, those that differ only in
    which of its overrides they carry and have the same seeds; other jobs are kept as they
    are."""
    pooled = set(pool or [])
    if seeds_per_job == 1 and not pooled:
        return jobs
    groups: dict[tuple[str, ...], dict[str, tuple[list[str], list[str]]]] = {}
    for job in jobs:
        seeds = [o.split("=", 1)[1] for o in job if o.startswith("seed=")]
        member = next((o for o in job if o in pooled), "")
        rest = tuple(o for o in job if not o.startswith("seed=") and o != member)
        own = [o for o in job if not o.startswith("seed=")]
        groups.setdefault(rest, {}).setdefault(member, (own, []))[1].extend(seeds)
    out = []
    for members in groups.values():
        seed_lists = {tuple(seeds) for _, seeds in members.values()}
        if len(members) > 1 and len(seed_lists) == 1 and "" not in members:
            own, seeds = next(iter(members.values()))
            extra = ",".join(f"'{member}'" for member in list(members)[1:])
            out += _chunks(own, seeds, seeds_per_job, [f"pool=[{extra}]"])
            continue
        for own, seeds in members.values():
            out += _chunks(own, seeds, seeds_per_job, [])
    return out


def _chunks(own: list[str], seeds: list[str], seeds_per_job: int, extra: list[str]):
    if not seeds:
        return [own + extra]
    size = seeds_per_job or len(seeds)
    return [
        [*own, f"seed={seeds[i]}", f"seeds=[{','.join(seeds[i : i + size])}]", *extra]
        for i in range(0, len(seeds), size)
    ]


class GroupedSweeper(BasicSweeper):
    def __init__(
        self,
        max_batch_size: int | None,
        params: dict[str, str] | None = None,
        seeds_per_job: int = 1,
        pool: list[str] | None = None,
    ) -> None:
        super().__init__(max_batch_size=max_batch_size, params=params)
        if seeds_per_job < 0:
            raise ValueError(f"hydra.sweeper.seeds_per_job={seeds_per_job}: must be >= 0")
        self.seeds_per_job = seeds_per_job
        self.pool = list(pool or [])

    def split_arguments(  # an instance method here: it needs seeds_per_job
        self, overrides: list[Override], max_batch_size: int | None
    ) -> list[list[list[str]]]:
        (jobs,) = BasicSweeper.split_arguments(overrides, None)
        jobs = group_seeds(jobs, self.seeds_per_job, self.pool)
        config = getattr(self, "config", None)  # set by setup(), i.e. in a sweep
        if config is not None:
            costs = self._expected_cpu_s(jobs)
            if costs is not None:
                order = longest_first(costs)
                jobs, costs = [jobs[i] for i in order], [costs[i] for i in order]
            plan = {"jobs": jobs} if costs is None else {"jobs": jobs, "expected_cpu_s": costs}
            sweep_dir = Path(config.hydra.sweep.dir)
            sweep_dir.mkdir(parents=True, exist_ok=True)
            (sweep_dir / PLAN_FILE).write_text(json.dumps(plan) + "\n")
        if max_batch_size is None:
            return [jobs]
        return list(BasicSweeper.split_overrides_to_chunks(jobs, max_batch_size))

    def _expected_cpu_s(self, jobs: list[list[str]]) -> list[float] | None:
        """Each job's expected CPU seconds from its composed config, or None if one does not
        compose or validate. The composed jobs are not composed again before launching
        (`validate_batch_is_legal`)."""
        from pipelines._common import to_config  # not at import: pipelines imports this module

        self._composed: set[tuple[str, ...]] = set()
        costs = []
        for job in jobs:
            try:
                cfg = self.hydra_context.config_loader.load_sweep_config(self.config, list(job))
                costs.append(expected_cpu_s(to_config(_task_config(cfg))))
            except (HydraException, OmegaConfBaseException, ValueError) as exc:
                log.debug("jobs kept in Hydra's order: %s does not compose (%s)", job, exc)
                return None
            self._composed.add(tuple(job))
        return costs

    def validate_batch_is_legal(self, batch: Sequence[Sequence[str]]) -> None:
        composed = getattr(self, "_composed", set())
        super().validate_batch_is_legal([job for job in batch if tuple(job) not in composed])


def longest_first(costs: list[float]) -> list[int]:
    """The jobs' indices by expected cost, longest first; equal costs keep their order."""
    return sorted(range(len(costs)), key=lambda i: -costs[i])


def _task_config(cfg: DictConfig) -> DictConfig:
    """A composed sweep config without its `hydra` node, as the task function receives it."""
    with read_write(cfg), open_dict(cfg):
        del cfg["hydra"]
    return cfg
