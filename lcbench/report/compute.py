"""Where the runs' time went: per experiment and stage, read from what the runs logged.

A training run logs its own cost (`perf/seconds` of its training loop, and the shares of it
spent updating the network, simulating, acting and storing, ...); a test run's cost is its
share of the laps its job's seeds drove together plus its own logging (or, logged before test
runs logged it, its duration). The sums are CPU-bound single-core work: a sweep running J jobs
in parallel takes about sum / J of wall time when the machine has J free cores.
"""

from __future__ import annotations

import pandas as pd

from lcbench.names import PERF_PREFIX, PERF_SHARES
from lcbench.report.tables import to_markdown

STAGE_ORDER = {"train": 0, "test": 1}


def compute_table(runs: pd.DataFrame) -> pd.DataFrame:
    """One row per (experiment, stage): runs, summed and mean run time, a training run's shares."""
    cols = ["experiment", "stage", "runs", "timed_runs", "total_min", "per_run_min", "cpu_min"]
    cols += ["decisions_per_run", "decisions_per_s", *(f"share_{k}" for k in PERF_SHARES)]
    rows = []
    if runs.empty:
        return pd.DataFrame(columns=cols)
    for (experiment, stage), df in runs.groupby(["experiment", "stage"], sort=True):
        timed = df[df["run_s"].notna()]
        seconds = float(timed["run_s"].sum())
        row = {
            "experiment": experiment,
            "stage": stage,
            "runs": len(df),
            "timed_runs": len(timed),
            "total_min": seconds / 60,
            "per_run_min": seconds / 60 / len(timed) if len(timed) else None,
        }
        cpu = timed[f"{PERF_PREFIX}cpu_seconds"] if f"{PERF_PREFIX}cpu_seconds" in timed else None
        if cpu is not None and cpu.notna().any():
            row["cpu_min"] = float(cpu.sum()) / 60
        if stage == "train" and seconds:
            row["decisions_per_run"] = float(timed[f"{PERF_PREFIX}decisions"].mean())
            row["decisions_per_s"] = float(timed[f"{PERF_PREFIX}decisions"].sum()) / seconds
            for k in PERF_SHARES:
                shares = timed[f"share_{k}"]
                weight = timed["run_s"][shares.notna()].sum()
                row[f"share_{k}"] = (shares * timed["run_s"]).sum() / weight if weight else None
        rows.append(row)
    table = pd.DataFrame(rows).reindex(columns=cols)
    order = table["stage"].map(lambda s: STAGE_ORDER.get(s, len(STAGE_ORDER)))
    return table.assign(_o=order).sort_values(["experiment", "_o"]).drop(columns="_o")


def _num(value, fmt: str) -> str:
    return "—" if value is None or pd.isna(value) else format(value, fmt)


def compute_display(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["Experiment", "Stage", "Runs", "Run time, summed (min)", "Per run (min)"]
    header += ["CPU time, summed (min)"]
    header += ["Decisions / run", "Decisions / s"]
    header += [f"{label} (% of training)" for label in PERF_SHARES.values()]
    rows = []
    for row in table.to_dict("records"):
        runs = str(row["runs"])
        if row["timed_runs"] != row["runs"]:
            runs += f" ({row['timed_runs']} timed)"
        out = [row["experiment"], row["stage"], runs]
        out += [_num(row["total_min"], ".1f"), _num(row["per_run_min"], ".2f")]
        out.append(_num(row["cpu_min"], ".1f"))
        out += [_num(row["decisions_per_run"], ",.0f"), _num(row["decisions_per_s"], ".0f")]
        out += [
            _num(row[f"share_{k}"] * 100 if pd.notna(row[f"share_{k}"]) else None, ".1f")
            for k in PERF_SHARES
        ]
        rows.append(out)
    return header, rows


INTRO = (
    "Read from MLflow: a training run's time is its training loop (`perf/seconds`, summed over "
    "its segments when it was resumed; a segment that was killed logged nothing and is not "
    "counted), split into the shares it logged; its CPU time is below its run time when other "
    "work shared the cores. A test run's time is its share of the test laps its job's seeds "
    "drove together and its own logging and video (`perf/seconds`; a run from before test runs "
    "logged it: its duration). A training run copied from one with the same rewards (tag "
    "`lcbench.copied_from`) cost nothing to train and is not timed. The runs are single-core work, "
    "so a sweep with J parallel jobs takes about the summed CPU time / J of wall time on J free "
    "cores, and more when other work shares them."
)


def compute_markdown(table: pd.DataFrame) -> str:
    header, rows = compute_display(table)
    lines = ["# Compute: where the runs' time went", "", INTRO, "", to_markdown(header, rows)]
    if table.empty:
        lines.append("No FINISHED runs in MLflow: nothing to account for.")
    return "\n".join(lines) + "\n"
