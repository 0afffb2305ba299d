"""Which of the paper's claims hold in which world, what each published-code option moves, and
what the baselines meet in each traffic setting (the calibration).

Worlds are named sets of env and agent options (conf/world/), found by the `lcbench.world` tag
of FINISHED test runs. Every comparison is paired by seed: two methods with the same seed meet
the same test laps, so a seed's difference is a like-for-like repeat, and the interval is a
bootstrap over seeds (as everywhere in the report).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lcbench.env.config import FILTER_ONLY_KEYS
from lcbench.names import METHOD_LABELS
from lcbench.report.bootstrap import NO_INTERVAL, Interval, bootstrap_ci
from lcbench.report.data import RunData
from lcbench.report.robust import poi_interval
from lcbench.report.tables import ABLATION_METRICS, BootstrapConfig, cell, per_run_stats

HOLDS, REVERSED, UNRESOLVED, NO_DATA = "holds", "reversed", "not resolved", "no runs"


@dataclass(frozen=True)
class Claim:
    """A claim as a paired difference over seeds: `metric` of `method` minus `baseline`
    (C5: test minus early training, of `method`); `sign` +1: the claim says the difference is
    positive, -1: negative. With a `margin` (non-inferiority), it holds when the interval lies
    above -margin and is reversed when it lies below -margin."""

    key: str
    text: str
    metric: str
    method: str
    baseline: str | None
    sign: int
    margin: float = 0.0
    digits: int = 2


CLAIMS = (
    Claim("C1", "Rule-based DQN is safer than DQN", "safety_rate", "rule_dqn", "dqn", +1),
    Claim(
        "C2",
        "Rule-based DQN is at least as fast as DQN",
        "avg_speed_mph",
        "rule_dqn",
        "dqn",
        +1,
        margin=0.5,
        digits=1,
    ),
    Claim(
        "C3", "Rule-based DQN changes lanes less than DQN", "lane_changes", "rule_dqn", "dqn", -1
    ),
    Claim(
        "C4",
        "Rule-based DQN is faster than rules only",
        "avg_speed_mph",
        "rule_dqn",
        "rules_only",
        +1,
        digits=1,
    ),
    Claim(
        "C5",
        "Rule-based DQN's lane changes fall from early training to test",
        "lane_changes",
        "rule_dqn",
        None,
        -1,
    ),
)


def verdict(iv: Interval, claim: Claim) -> str:
    """holds / reversed / not resolved from the interval of the claim's difference."""
    if iv.n == 0 or math.isnan(iv.estimate):
        return NO_DATA
    if iv.n < 2:
        return UNRESOLVED
    low, high = (iv.low, iv.high) if claim.sign > 0 else (-iv.high, -iv.low)
    if low > -claim.margin:
        return HOLDS
    if high < -claim.margin:
        return REVERSED
    return UNRESOLVED


FILTER_ONLY_PARAMS = frozenset(f"env.{key}" for key in FILTER_ONLY_KEYS)


def world_options(data: RunData, world: str, reference: str, experiments: list[str]) -> set[str]:
    """The params that set `world`'s test runs apart from the `reference` world's runs of the
    same method and seed."""
    own = data.select("test", world=world, experiment=experiments)
    ref = data.select("test", world=reference, experiment=experiments)
    pairs = own.merge(ref, on=["method", "seed"], suffixes=("", "_ref"))
    keys: set[str] = set()
    for a, b in zip(pairs["options"], pairs["options_ref"], strict=True):
        keys |= {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
    return keys


def stands_in(
    data: RunData, world: str, method: str, experiments: list[str], reference: str = "default"
) -> bool:
    """Whether the `reference` world's runs of `method` are `world`'s own: the method runs with
    the rule filter off and the world's options act only through the filter (FILTER_ONLY_KEYS),
    so its runs would be the reference's bit for bit; they hash the same (acting_values), and
    the sweep finds the reference's runs instead of computing them again."""
    if world == reference:
        return False
    ref = data.select("test", world=reference, experiment=experiments, method=method)
    if ref.empty or (ref["rules"] != "off").any():
        return False
    options = world_options(data, world, reference, experiments)
    return bool(options) and options <= FILTER_ONLY_PARAMS


def world_test_runs(
    data: RunData, world: str, experiments: list[str], reference: str = "default"
) -> pd.DataFrame:
    """The world's test runs; for a method with none of its own that the world cannot affect
    (`stands_in`), the reference world's."""
    own = data.select("test", world=world, experiment=experiments)
    ref = data.select("test", world=reference, experiment=experiments)
    missing = [m for m in ref["method"].drop_duplicates() if m not in set(own["method"])]
    borrowed = [
        ref[ref["method"] == method]
        for method in missing
        if stands_in(data, world, method, experiments, reference)
    ]
    return pd.concat([own, *borrowed], ignore_index=True) if borrowed else own


def _by_seed(stats: pd.DataFrame, method: str, metric: str) -> pd.Series:
    sub = stats[stats["method"] == method]
    return sub.groupby("seed")[metric].first()


def early_training_lane_changes(
    data: RunData, world: str, experiments: list[str], method: str, episodes: int
) -> pd.Series:
    """Per seed: mean lane changes of the first `episodes` training episodes."""
    runs = data.select("train", world=world, experiment=experiments, method=method)
    out = {}
    for run in runs.to_dict("records"):
        ep = data.episodes_of([run["run_id"]])
        if "lane_changes" not in ep.columns or ep.empty:
            continue
        first = ep.sort_values("step")["lane_changes"].astype(float).head(episodes)
        out[run["seed"]] = float(first.mean())
    return pd.Series(out, dtype=float)


def _claim_sides(claim: Claim, stats: pd.DataFrame, early: pd.Series):
    """Per seed, the claim's two sides over the seeds that have both, and those seeds."""
    a = _by_seed(stats, claim.method, claim.metric)
    b = early if claim.baseline is None else _by_seed(stats, claim.baseline, claim.metric)
    seeds = sorted(set(a.dropna().index) & set(b.dropna().index))
    return a.loc[seeds].to_numpy(float), b.loc[seeds].to_numpy(float), seeds


def claim_difference(
    claim: Claim, stats: pd.DataFrame, early: pd.Series, boot: BootstrapConfig
) -> tuple[Interval, list[int]]:
    """The paired difference of a claim over the seeds that have both sides."""
    a, b, seeds = _claim_sides(claim, stats, early)
    if not seeds:
        return NO_INTERVAL, []
    return bootstrap_ci(a - b, **boot.kwargs()), seeds


def claim_improvement(
    claim: Claim, stats: pd.DataFrame, early: pd.Series, boot: BootstrapConfig
) -> Interval:
    """The probability that a seed of the claim's side improves on a seed of the other in the
    claim's direction (Agarwal et al.; ties half, every pair of the same seeds as the
    difference; C2's margin plays no part), with its stratified bootstrap interval."""
    a, b, _ = _claim_sides(claim, stats, early)
    return poi_interval(a, b, sign=claim.sign, **boot.kwargs())


def claims_matrix(
    data: RunData,
    worlds: list[str],
    experiments: list[str],
    boot: BootstrapConfig,
    early_episodes: int = 10,
) -> pd.DataFrame:
    """One row per (world, claim): the difference, its interval, the seeds, the verdict."""
    rows = []
    for world in worlds:
        stats = per_run_stats(data, world_test_runs(data, world, experiments))
        early = early_training_lane_changes(data, world, experiments, "rule_dqn", early_episodes)
        for claim in CLAIMS:
            iv, seeds = claim_difference(claim, stats, early, boot)
            poi = claim_improvement(claim, stats, early, boot)
            rows.append(
                {
                    "world": world,
                    "claim": claim.key,
                    "text": claim.text,
                    "difference": iv.estimate,
                    "low": iv.low,
                    "high": iv.high,
                    "n_seeds": iv.n,
                    "seeds": ",".join(str(s) for s in seeds),
                    "verdict": verdict(iv, claim),
                    "poi": poi.estimate,
                    "poi_low": poi.low,
                    "poi_high": poi.high,
                }
            )
    return pd.DataFrame(
        rows,
        columns=[
            "world",
            "claim",
            "text",
            "difference",
            "low",
            "high",
            "n_seeds",
            "seeds",
            "verdict",
            "poi",
            "poi_low",
            "poi_high",
        ],
    )


def _signed(value: float, digits: int) -> str:
    return f"{value:+.{digits}f}"


def claim_cell(row: dict) -> str:
    claim = next(c for c in CLAIMS if c.key == row["claim"])
    if row["verdict"] == NO_DATA:
        return NO_DATA
    d = claim.digits
    return (
        f"{row['verdict']}: {_signed(row['difference'], d)} "
        f"[{_signed(row['low'], d)}, {_signed(row['high'], d)}] (n={row['n_seeds']})"
    )


def poi_cell(row: dict) -> str:
    if row["verdict"] == NO_DATA or math.isnan(row["poi"]):
        return NO_DATA
    return f"{row['poi']:.2f} [{row['poi_low']:.2f}, {row['poi_high']:.2f}]"


def claims_display(matrix: pd.DataFrame, worlds: list[str]) -> tuple[list[str], list[list[str]]]:
    """Per world: each claim's cell, then its probability of improvement."""
    header = ["World"]
    for c in CLAIMS:
        header += [f"{c.key}: {c.text}", f"{c.key}: P(improvement)"]
    rows = []
    for world in worlds:
        sub = matrix[matrix["world"] == world].set_index("claim")
        out = [world]
        for c in CLAIMS:
            row = sub.loc[c.key].to_dict() | {"claim": c.key}
            out += [claim_cell(row), poi_cell(row)]
        rows.append(out)
    return header, rows


# ----------------------------------------------------------------------------- one at a time
def world_table(
    data: RunData,
    worlds: list[str],
    experiments: list[str],
    boot: BootstrapConfig,
    methods=("dqn", "rule_dqn"),
    reference: str = "default",
) -> pd.DataFrame:
    """Per (world, method): each metric's mean and interval over seeds, and its paired
    difference to the same method in the `reference` world (same seeds)."""
    ref = per_run_stats(data, world_test_runs(data, reference, experiments))
    rows = []
    for world in worlds:
        stats = per_run_stats(data, world_test_runs(data, world, experiments, reference))
        own = set(data.select("test", world=world, experiment=experiments)["method"])
        for method in methods:
            sub = stats[stats["method"] == method]
            row = {"world": world, "method": method, "n_seeds": int(sub["seed"].nunique())}
            row["runs_of"] = world if method in own or sub.empty else reference
            row["seeds"] = ",".join(str(s) for s in sorted(sub["seed"].dropna().astype(int)))
            for m in ABLATION_METRICS:
                iv = bootstrap_ci(sub[m.key].to_numpy(float), **boot.kwargs())
                row[m.key], row[f"{m.key}_lo"], row[f"{m.key}_hi"] = iv.estimate, iv.low, iv.high
                a = sub.groupby("seed")[m.key].first()
                b = ref[ref["method"] == method].groupby("seed")[m.key].first()
                seeds = sorted(set(a.dropna().index) & set(b.dropna().index))
                diff = (a.loc[seeds] - b.loc[seeds]).to_numpy(float) if seeds else []
                d = bootstrap_ci(diff, **boot.kwargs())
                row[f"{m.key}_delta"], row[f"{m.key}_delta_lo"] = d.estimate, d.low
                row[f"{m.key}_delta_hi"] = d.high
            rows.append(row)
    return pd.DataFrame(rows)


def world_display(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["World", "Method", "Seeds", *(m.label for m in ABLATION_METRICS)]
    rows = []
    for row in table.to_dict("records"):
        seeds = str(row["n_seeds"])
        borrowed = row.get("runs_of", row["world"]) != row["world"]
        if borrowed:  # Δ is 0 by construction
            seeds += f" ({row['runs_of']}'s runs: the options act only through the rule filter)"
        out = [row["world"], METHOD_LABELS.get(row["method"], row["method"]), seeds]
        for m in ABLATION_METRICS:
            text = cell(row, m)
            delta = row.get(f"{m.key}_delta")
            if row["n_seeds"] and not borrowed and delta is not None and not math.isnan(delta):
                text += f"; Δ {_signed(delta, m.digits)}"
                lo, hi = row[f"{m.key}_delta_lo"], row[f"{m.key}_delta_hi"]
                text += f" [{_signed(lo, m.digits)}, {_signed(hi, m.digits)}]"
            out.append(text)
        rows.append(out)
    return header, rows


# ----------------------------------------------------------------------------- calibration
CALIBRATION_KEYS = ("env.traffic_density", "env.traffic_speed_range", "env.traffic_sees_ego")
CALIBRATION_METRICS = ("avg_speed_mph", "lane_changes", "collisions_per_100km", "sensed_vehicles")


def _speed_range(text) -> str:
    try:
        low, high = json.loads(text)
        return f"{low:g}–{high:g} m/s"
    except (TypeError, ValueError):
        return str(text)


def calibration_table(data: RunData, experiment: str) -> pd.DataFrame:
    """Per traffic setting and baseline: its test laps' speed, lane changes, collisions and
    cars sensed in the grid (means over the laps of its seed(s))."""
    runs = data.select("test", experiment=experiment)
    if runs.empty:
        return pd.DataFrame(columns=["density", "speed_range", "sees_ego", "method"])
    stats = per_run_stats(data, runs).set_index("run_id")
    rows = []
    for run in runs.to_dict("records"):
        ep = data.episodes_of([run["run_id"]])
        sensed = ep["sensed_vehicles"].astype(float).mean() if "sensed_vehicles" in ep else np.nan
        s = stats.loc[run["run_id"]]
        rows.append(
            {
                "density": float(run["env.traffic_density"] or "nan"),
                "speed_range": _speed_range(run["env.traffic_speed_range"]),
                "sees_ego": run["env.traffic_sees_ego"],
                "method": run["method"],
                "avg_speed_mph": s["avg_speed_mph"],
                "lane_changes": s["lane_changes"],
                "collisions_per_100km": s["collisions_per_100km"],
                "sensed_vehicles": sensed,
                "n_episodes": s["n_episodes"],
            }
        )
    df = pd.DataFrame(rows)
    keys = ["density", "speed_range", "sees_ego", "method"]
    return df.groupby(keys, as_index=False).mean(numeric_only=True).sort_values(keys)


def calibration_display(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """One row per traffic setting; per baseline its speed / lane changes / collisions, and the
    cars in the grid (the same traffic for every baseline, so their mean)."""
    methods = sorted(set(table["method"])) if len(table) else []
    header = ["Density (veh/km/lane)", "Desired speeds", "Traffic sees ego", "Cars in grid"]
    header += [f"{METHOD_LABELS.get(m, m)}: MPH / lane changes / coll. per 100 km" for m in methods]
    rows = []
    if table.empty:
        return header, rows
    for (density, speeds, sees), sub in table.groupby(
        ["density", "speed_range", "sees_ego"], sort=True
    ):
        out = [f"{density:g}", speeds, str(sees), f"{sub['sensed_vehicles'].mean():.1f}"]
        for m in methods:
            r = sub[sub["method"] == m]
            if r.empty:
                out.append("—")
                continue
            r = r.iloc[0]
            out.append(
                f"{r['avg_speed_mph']:.1f} / {r['lane_changes']:.1f} / "
                f"{r['collisions_per_100km']:.1f}"
            )
        rows.append(out)
    return header, rows
