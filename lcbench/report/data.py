"""Read lcbench runs back from MLflow into two tidy tables.

The report talks to MLflow only through `MlflowClient`, so the same code reads a local SQLite
store or a remote tracking server. Only FINISHED runs count: a RUNNING or FAILED run is a sweep
still in progress or a crash, and its partial numbers must not enter the table.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from mlflow.entities import ViewType
from mlflow.tracking import MlflowClient
from tqdm.auto import tqdm

from lcbench import semantics, tracking
from lcbench.config import Config
from lcbench.names import (
    EPISODE_METRICS,
    IMPORTED_TAG,
    LEARNING_METHODS,
    MEAN_LANE_CHANGES,
    MEAN_SPEED,
    PERF_PREFIX,
    PERF_SHARES,
    PERF_TOTALS,
    SAFETY_RATE,
    SEMANTICS_TAG,
    TAGS,
    VERSION_TAG_PREFIX,
)

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]

SUMMARY_METRICS = (SAFETY_RATE, MEAN_SPEED, MEAN_LANE_CHANGES)
# A training run's cost (`perf/<name>`, one value per training segment: a resumed run logs one
# per start). Totals add up over segments; shares are of the seconds.
PERF_COLUMNS = (
    "run_s",
    *(f"{PERF_PREFIX}{k}" for k in PERF_TOTALS[1:]),
    *(f"share_{k}" for k in PERF_SHARES),
)

# Columns that identify one logical run: its config (hash) in a sweep; a repeated one (a rerun
# of the same config) keeps only the newest.
RUN_KEY = ("experiment", "config_hash", "stage")
# Params the report reads besides the tags: the calibration's traffic settings, the core.
PARAM_COLUMNS = (
    "env.traffic_density",
    "env.traffic_speed_range",
    "env.traffic_sees_ego",
    "env.traffic_core",
)


def run_options(params: dict[str, str]) -> dict[str, str]:
    """A run's params that say what it computes: all but its bookkeeping (identity.NOT_HASHED),
    its seed and empty mappings, so that two runs' options differ where their worlds do. A key
    a run does not have (it ran before the key existed) is today's default, which computes what
    the run did (a new key hashes as before it existed, or the semantics version moves)."""
    return {
        k: v
        for k, v in {**_DEFAULT_PARAMS, **params}.items()
        if k != "seed"
        and v != "{}"
        and not any(k == n or k.startswith(f"{n}.") for n in tracking.NOT_HASHED)
    }


_DEFAULT_PARAMS = tracking.flatten(dataclasses.asdict(Config()))


def current_semantics(method: str | None) -> str:
    """The semantics tag a run of this method made by today's code carries."""
    versions = {"env": semantics.ENV}
    if method in LEARNING_METHODS:
        versions["learner"] = semantics.LEARNER
    return ",".join(f"{k}={v}" for k, v in versions.items())


def resolve_tracking_uri(uri: str | None = None) -> str:
    """An explicit URI, else MLFLOW_TRACKING_URI, else the project's SQLite store."""
    return tracking.resolve_tracking_uri(uri)


@dataclass
class RunData:
    """What the report knows: one row per run, and one row per (run, episode)."""

    runs: pd.DataFrame
    episodes: pd.DataFrame
    tracking_uri: str
    notes: list[str] = field(default_factory=list)

    def select(self, stage: str, **tags) -> pd.DataFrame:
        """Runs of a stage whose tags equal the given values (None means any)."""
        df = self.runs[self.runs["stage"] == stage]
        for key, value in tags.items():
            if value is None:
                continue
            if isinstance(value, (list, tuple, set)):
                df = df[df[key].isin(list(value))]
            else:
                df = df[df[key] == value]
        return df

    def episodes_of(self, run_ids) -> pd.DataFrame:
        return self.episodes[self.episodes["run_id"].isin(list(run_ids))]


def _experiment_ids(client: MlflowClient, names: list[str] | None) -> list[str]:
    exps, token = [], None
    while True:
        page = tracking.retry(
            client.search_experiments, view_type=ViewType.ACTIVE_ONLY, page_token=token
        )
        exps.extend(page)
        token = page.token
        if not token:
            break
    if names:
        exps = [e for e in exps if e.name in set(names)]
    return [e.experiment_id for e in exps]


def _seed(value: str | None) -> int | None:
    try:
        return int(value) if value is not None else None
    except ValueError:
        return None


def _history(client: MlflowClient, run_id: str, stage: str) -> pd.DataFrame:
    """Per-episode metrics of one run, wide; a step logged twice keeps its latest value."""
    frames = []
    for name in EPISODE_METRICS.get(stage, ()):
        hist = tracking.retry(client.get_metric_history, run_id, f"{stage}/{name}")
        if not hist:
            continue
        df = pd.DataFrame(
            {
                "step": [m.step for m in hist],
                "ts": [m.timestamp for m in hist],
                "value": [m.value for m in hist],
            }
        )
        df = df.sort_values(["step", "ts"]).drop_duplicates("step", keep="last")
        frames.append(df.set_index("step")["value"].rename(name))
    if not frames:
        return pd.DataFrame()
    wide = pd.concat(frames, axis=1).sort_index()
    wide.index.name = "step"
    wide = wide.reset_index()
    wide.insert(0, "run_id", run_id)
    return wide


def _train_cost(client: MlflowClient, run) -> dict:
    """A training run's logged cost, summed over its segments (see PERF_TOTALS)."""
    keys = [f"{PERF_PREFIX}{k}" for k in PERF_TOTALS]
    keys += [f"{PERF_PREFIX}share_{k}" for k in PERF_SHARES]
    rid = run.info.run_id
    segments = tracking.retry(client.get_metric_history, rid, f"{PERF_PREFIX}seconds")
    if len(segments) > 1:
        hist = {
            k: {m.step: m.value for m in tracking.retry(client.get_metric_history, rid, k)}
            for k in keys
        }
    else:
        hist = {k: {0: run.data.metrics[k]} for k in keys if k in run.data.metrics}
    seconds = hist.get(f"{PERF_PREFIX}seconds", {})
    total = sum(seconds.values())
    cost = {"run_s": total if seconds else None}
    for k in PERF_TOTALS[1:]:
        values = hist.get(f"{PERF_PREFIX}{k}")
        cost[f"{PERF_PREFIX}{k}"] = sum(values.values()) if values else None
    for k in PERF_SHARES:
        values = hist.get(f"{PERF_PREFIX}share_{k}")
        weighted = sum(v * seconds.get(step, 0.0) for step, v in (values or {}).items())
        cost[f"share_{k}"] = weighted / total if values and total else None
    return cost


def _test_cost(run) -> dict:
    """A test run's cost: its share of the laps driven with its job's other seeds and its own
    logging (`perf/seconds`, `perf/cpu_seconds`); a run logged before test runs logged them ran
    its laps alone: its duration, start to end."""
    metrics = run.data.metrics
    if f"{PERF_PREFIX}seconds" in metrics:
        return {
            "run_s": metrics[f"{PERF_PREFIX}seconds"],
            f"{PERF_PREFIX}cpu_seconds": metrics.get(f"{PERF_PREFIX}cpu_seconds"),
        }
    end, start = run.info.end_time, run.info.start_time
    return {"run_s": (end - start) / 1000 if end and start else None}


def load_runs(
    tracking_uri: str | None = None,
    *,
    mlflow_experiments: list[str] | None = None,
    stages: tuple[str, ...] = ("train", "test"),
    progress: bool = True,
    any_semantics: bool = False,
) -> RunData:
    """Every FINISHED lcbench run of the given stages, with its per-episode history; only runs
    computed under today's semantics versions (`lcbench.semantics`) unless `any_semantics`."""
    uri = resolve_tracking_uri(tracking_uri)
    if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).exists():
        # Reading must not create an empty store and then report that nothing ran.
        raise tracking.TrackingError(
            f"no MLflow store at {uri.removeprefix('sqlite:///')}: run the train pipeline first, "
            "or point MLFLOW_TRACKING_URI / tracking_uri at the store"
        )
    client = tracking.connect(uri)
    notes: list[str] = []
    exp_ids = _experiment_ids(client, mlflow_experiments)
    rows = []
    if exp_ids:
        for stage in stages:
            flt = f"tags.`{TAGS['stage']}` = '{stage}' and attributes.status = 'FINISHED'"
            for run in tracking.search_all(client, exp_ids, flt):
                tags = run.data.tags
                row = {
                    "run_id": run.info.run_id,
                    "experiment_id": run.info.experiment_id,
                    "start_time": run.info.start_time,
                    "run_name": run.info.run_name,
                }
                for col, tag in TAGS.items():
                    row[col] = tags.get(tag)
                row["seed"] = _seed(row["seed"])
                row["experiment"] = row["experiment"] or "adhoc"
                row["world"] = row["world"] or "default"
                row["semantics"] = tags.get(SEMANTICS_TAG)
                row["versions"] = {
                    k.removeprefix(VERSION_TAG_PREFIX): v
                    for k, v in tags.items()
                    if k.startswith(VERSION_TAG_PREFIX)
                }
                for name in PARAM_COLUMNS:
                    row[name] = run.data.params.get(name)
                row["options"] = run_options(run.data.params)
                # the id the run was made with: an imported run's id in the store it came from
                row["source_run_id"] = tags.get(IMPORTED_TAG) or run.info.run_id
                for key in SUMMARY_METRICS:
                    row[key] = run.data.metrics.get(key)
                row.update(_train_cost(client, run) if stage == "train" else _test_cost(run))
                rows.append(row)
    cols = ["run_id", "experiment_id", "start_time", "run_name", *TAGS, "semantics", "versions"]
    cols += [*PARAM_COLUMNS, "options", "source_run_id", *SUMMARY_METRICS, *PERF_COLUMNS]
    runs = pd.DataFrame(rows, columns=cols)
    if not runs.empty and not any_semantics:
        stale = runs["semantics"] != runs["method"].map(current_semantics)
        if stale.any():
            notes.append(
                f"{int(stale.sum())} run(s) computed under other semantics versions than "
                f"today's code ignored (lcbench.semantics; today: "
                f"{current_semantics(LEARNING_METHODS[0])})."
            )
            runs = runs[~stale]
    if not runs.empty:
        runs = runs.sort_values("start_time")
        key = runs[list(RUN_KEY)].assign(config_hash=runs["config_hash"].fillna(runs["run_id"]))
        dup = key.duplicated(keep="last")
        if dup.any():
            notes.append(
                f"{int(dup.sum())} older duplicate run(s) of the same config ignored "
                "(the newest FINISHED run of each config hash, stage and experiment is used)."
            )
            runs = runs[~dup]
        runs = runs.reset_index(drop=True)
    histories = []
    it = runs.itertuples(index=False)
    for run in tqdm(it, total=len(runs), desc="reading MLflow runs", disable=not progress):
        hist = _history(client, run.run_id, run.stage)
        if not hist.empty:
            histories.append(hist)
    episodes = (
        pd.concat(histories, ignore_index=True)
        if histories
        else pd.DataFrame(columns=["run_id", "step"])
    )
    log.info("read %d runs and %d episode rows from %s", len(runs), len(episodes), uri)
    return RunData(runs=runs, episodes=episodes, tracking_uri=uri, notes=notes)


def package_versions(runs: pd.DataFrame) -> list[list[str]]:
    """[package, version, number of runs] for each version of a package the runs recorded
    when they ran (tags `lcbench.version.<package>`), in `tracking.PACKAGES` order, then the
    kinds of CPU they computed on (tag `lcbench.cpu`)."""
    if "versions" not in runs:
        return []
    counts = Counter(
        (package, version)
        for versions in runs["versions"]
        if isinstance(versions, dict)
        for package, version in versions.items()
    )
    order = {package: i for i, package in enumerate(tracking.PACKAGES)}
    ranked = sorted(counts.items(), key=lambda c: (order.get(c[0][0], len(order)), c[0][0], -c[1]))
    rows = [[package, version, str(n)] for (package, version), n in ranked]
    if "cpu" in runs:  # the CPU kind (tag lcbench.cpu; runs from before the tag have none)
        cpus = Counter(c if isinstance(c, str) else "not recorded" for c in runs["cpu"])
        rows += [["CPU", cpu, str(n)] for cpu, n in cpus.most_common()]
    return rows
