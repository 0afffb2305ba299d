"""Transfer between simulators: a policy trained in one traffic model, tested in the other.

A transfer test run (tag `lcbench.test_core`, from `test.traffic_core`) drives a train run's
policy in another traffic core than the one it trained in. Its pair is the test of the same
train run in its own traffic (a test run without that tag naming the same train run), so the
difference of a seed is what the change of traffic alone does to one policy on laps of the same
seeds; the interval is a bootstrap over seeds, as everywhere in the report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd

from lcbench.checks import fail
from lcbench.config import check_name
from lcbench.env.config import TRAFFIC_CORES
from lcbench.names import CORE_LABELS, LEARNING_METHODS, METHOD_LABELS
from lcbench.report.bootstrap import bootstrap_ci, paired_difference_ci
from lcbench.report.data import RunData
from lcbench.report.tables import (
    METRICS,
    NO_RUNS,
    BootstrapConfig,
    cell,
    per_run_stats,
    source_run_id,
)

SIDES = ("home", "away")  # tested in the training core, in the other one


@dataclass(frozen=True)
class Direction:
    """Policies trained in `world` (conf/world/), tested in traffic core `core`."""

    world: str
    core: str

    @classmethod
    def parse(cls, text: str, key: str = "transfer_directions") -> Direction:
        """'<world>:<core>', e.g. 'default:sumo'; a bad one is a one-line ConfigError."""
        world, sep, core = str(text).partition(":")
        if not sep or core not in TRAFFIC_CORES:
            fail(key, text, f"expected <world>:<core>, core one of {', '.join(TRAFFIC_CORES)}")
        check_name(key, world)
        return cls(world, core)


def _newest_per_train_run(runs: pd.DataFrame) -> pd.DataFrame:
    runs = runs[runs["train_run_id"].notna()]
    return runs.sort_values("start_time").drop_duplicates("train_run_id", keep="last")


def transfer_pairs(
    data: RunData,
    direction: Direction,
    method: str,
    home_experiments: list[str],
    transfer_experiments: list[str],
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(home, away) test runs of `method`'s policies trained in the direction's world, one row
    each per train run that has both, in the same order (by seed): away is its newest transfer
    test in the direction's core (in `transfer_experiments`), home its newest test in its own
    traffic (in `home_experiments` or `transfer_experiments`)."""
    tests = data.select("test", world=direction.world, method=method)
    transfer = tests["test_core"].notna()
    away = tests[transfer & (tests["test_core"] == direction.core)]
    away = _newest_per_train_run(away[away["experiment"].isin(transfer_experiments)])
    home = tests[~transfer]
    home = home[home["experiment"].isin([*home_experiments, *transfer_experiments])]
    home = _newest_per_train_run(home)
    both = sorted(set(away["train_run_id"]) & set(home["train_run_id"]))
    away = away.set_index("train_run_id").loc[both].reset_index()
    home = home.set_index("train_run_id").loc[both].reset_index()
    order = away["seed"].argsort(kind="stable").to_numpy()
    return home.iloc[order].reset_index(drop=True), away.iloc[order].reset_index(drop=True)


def _core_of(runs: pd.DataFrame) -> str | None:
    cores = runs["env.traffic_core"].dropna() if "env.traffic_core" in runs else []
    return str(cores.iloc[0]) if len(cores) else None


def transfer_table(
    data: RunData,
    directions: list[Direction],
    home_experiments: list[str],
    transfer_experiments: list[str],
    boot: BootstrapConfig,
    methods=LEARNING_METHODS,
) -> pd.DataFrame:
    """One row per (direction, method): each metric's mean over the paired seeds [interval] in
    the training traffic (home) and in the other (away), and the paired difference away minus
    home per seed with its bootstrap interval."""
    rows = []
    for direction in directions:
        for method in methods:
            home, away = transfer_pairs(
                data, direction, method, home_experiments, transfer_experiments
            )
            row = {
                "world": direction.world,
                "train_core": _core_of(home) or _core_of(away),
                "test_core": direction.core,
                "method": method,
                "n_seeds": len(away),
                "seeds": ",".join(str(int(s)) for s in away["seed"].dropna()),
                "home_run_ids": ",".join(source_run_id(r) for r in home.to_dict("records")),
                "away_run_ids": ",".join(source_run_id(r) for r in away.to_dict("records")),
            }
            stats = {
                side: per_run_stats(data, runs).set_index("run_id").loc[list(runs["run_id"])]
                for side, runs in (("home", home), ("away", away))
            }
            for m in METRICS:
                values = {side: stats[side][m.key].to_numpy(float) for side in SIDES}
                for side in SIDES:
                    iv = bootstrap_ci(values[side], **boot.kwargs())
                    row[f"{m.key}_{side}"] = iv.estimate
                    row[f"{m.key}_{side}_lo"], row[f"{m.key}_{side}_hi"] = iv.low, iv.high
                d = paired_difference_ci(values["away"], values["home"], **boot.kwargs())
                row[f"{m.key}_delta"], row[f"{m.key}_delta_lo"] = d.estimate, d.low
                row[f"{m.key}_delta_hi"] = d.high
            rows.append(row)
    return pd.DataFrame(rows)


def core_label(core: str | None, world: str = "") -> str:
    """The traffic a core drives (highway-env, SUMO); without runs to tell, the world."""
    if not isinstance(core, str):
        return f"world {world}" if world else "?"
    return CORE_LABELS.get(core, core)


def direction_label(row: dict) -> str:
    """'highway-env → SUMO' (trained in, tested in)."""
    home = core_label(row.get("train_core"), row["world"])
    return f"{home} → {core_label(row['test_core'])}"


def _signed(value: float, digits: int) -> str:
    return f"{value:+.{digits}f}"


def transfer_cell(row: dict, m) -> str:
    """'home [lo, hi] → away [lo, hi]; Δ +d [lo, hi]', or 'no runs'."""
    if not row.get("n_seeds"):
        return NO_RUNS
    sides = [
        cell(
            {
                "n_seeds": row["n_seeds"],
                m.key: row[f"{m.key}_{side}"],
                f"{m.key}_lo": row[f"{m.key}_{side}_lo"],
                f"{m.key}_hi": row[f"{m.key}_{side}_hi"],
            },
            m,
        )
        for side in SIDES
    ]
    text = " → ".join(sides)
    delta = row[f"{m.key}_delta"]
    if not math.isnan(delta):
        lo, hi = row[f"{m.key}_delta_lo"], row[f"{m.key}_delta_hi"]
        text += f"; Δ {_signed(delta, m.digits)} [{_signed(lo, m.digits)}, {_signed(hi, m.digits)}]"
    return text


def transfer_display(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["Trained in", "Tested in", "World", "Method", "Seeds"]
    header += [f"{m.label}: own traffic → other; Δ" for m in METRICS]
    rows = []
    for row in table.to_dict("records"):
        out = [
            core_label(row.get("train_core"), row["world"]),
            core_label(row["test_core"]),
            row["world"],
            METHOD_LABELS.get(row["method"], row["method"]),
            str(row["n_seeds"]),
        ]
        rows.append(out + [transfer_cell(row, m) for m in METRICS])
    return header, rows
