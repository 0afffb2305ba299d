"""The paper's table and the reward ablation, computed from per-episode test metrics.

Each test run (one seed) is reduced to one number per metric, and the table gives the mean over
seeds with a bootstrap interval over seeds: seeds, not episodes, are the independent repeats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lcbench.names import (
    MEAN_LANE_CHANGES,
    MEAN_SPEED,
    METHOD_LABELS,
    METHODS,
    REWARDS,
    SAFETY_RATE,
)
from lcbench.report.bootstrap import (
    Interval,
    bootstrap_ci,
    paired_difference_ci,
    unpaired_difference_ci,
)
from lcbench.report.data import RunData


@dataclass(frozen=True)
class Metric:
    key: str
    label: str
    digits: int


METRICS = (
    Metric("avg_speed_mph", "Average speed (MPH)", 1),
    Metric("lane_changes", "Lane changes / episode", 2),
    Metric("safety_rate", "Safety rate", 2),
    Metric("collisions_per_100km", "Collisions / 100 km", 2),
)
ABLATION_METRICS = (*METRICS, Metric("chain_collisions", "Chain collisions / episode", 2))

# docs/paper.md, table "Results": 10 test episodes after 100 training episodes, one seed.
PAPER_VALUES = {
    "dqn": {"avg_speed_mph": 46.0, "lane_changes": 36.20, "safety_rate": 0.2},
    "rule_dqn": {"avg_speed_mph": 47.0, "lane_changes": 8.80, "safety_rate": 0.8},
}

NO_RUNS = "no runs"


@dataclass
class BootstrapConfig:
    """Interval settings; the fixed seed makes two reports of one store identical."""

    confidence: float = 0.95
    n_resamples: int = 10_000
    seed: int = 0

    def kwargs(self) -> dict:
        return {"confidence": self.confidence, "n_resamples": self.n_resamples, "seed": self.seed}


def per_run_stats(data: RunData, runs: pd.DataFrame) -> pd.DataFrame:
    """One row per test run: its episodes reduced to the table's metrics.

    Falls back to the run's summary metrics where the per-episode history is missing.
    """
    cols = ["run_id", "experiment", "method", "reward", "rules", "seed", "n_episodes"]
    cols += [m.key for m in ABLATION_METRICS]
    rows = []
    for run in runs.to_dict("records"):
        ep = data.episodes_of([run["run_id"]])
        row = {k: run[k] for k in ("run_id", "experiment", "method", "reward", "rules", "seed")}
        row["n_episodes"] = len(ep)

        def col(name, ep=ep):
            return ep[name].astype(float) if name in ep.columns else pd.Series(dtype=float)

        speed, lanes, coll = col("avg_speed_mph"), col("lane_changes"), col("collisions")
        dist, chain = col("distance_m"), col("chain_collisions")
        row["avg_speed_mph"] = speed.mean() if speed.notna().any() else _summary(run, MEAN_SPEED)
        row["lane_changes"] = (
            lanes.mean() if lanes.notna().any() else _summary(run, MEAN_LANE_CHANGES)
        )
        row["safety_rate"] = (
            (coll.dropna() == 0).mean() if coll.notna().any() else _summary(run, SAFETY_RATE)
        )
        total_km = dist.sum() / 1000.0 if dist.notna().any() else float("nan")
        row["collisions_per_100km"] = (
            coll.sum() / total_km * 100.0 if coll.notna().any() and total_km > 0 else float("nan")
        )
        row["chain_collisions"] = chain.mean() if chain.notna().any() else float("nan")
        row["summary_mismatch"] = _mismatch(run, row)
        rows.append(row)
    return pd.DataFrame(rows, columns=[*cols, "summary_mismatch"])


# Summary metric the test stage logged -> the same number recomputed from its episodes.
_SUMMARY_OF = {
    SAFETY_RATE: "safety_rate",
    MEAN_SPEED: "avg_speed_mph",
    MEAN_LANE_CHANGES: "lane_changes",
}


def _mismatch(run: dict, row: dict) -> str:
    """Summaries that disagree with the episode history (e.g. an episode logged twice)."""
    bad = []
    for key, col in _SUMMARY_OF.items():
        logged = _summary(run, key)
        if not math.isnan(logged) and not math.isclose(
            logged, row[col], rel_tol=1e-6, abs_tol=1e-9
        ):
            bad.append(f"{key}={logged:g} vs {row[col]:g} from episodes")
    return "; ".join(bad)


def _summary(run: dict, key: str) -> float:
    value = run.get(key)
    return float(value) if value is not None and not pd.isna(value) else float("nan")


def _summarize(stats: pd.DataFrame, metrics, boot: BootstrapConfig) -> dict:
    out = {
        "n_seeds": int(stats["seed"].nunique()) if len(stats) else 0,
        "seeds": ",".join(str(s) for s in sorted(stats["seed"].dropna().astype(int).unique())),
    }
    for m in metrics:
        iv = bootstrap_ci(stats[m.key].to_numpy(dtype=float), **boot.kwargs())
        out[m.key], out[f"{m.key}_lo"], out[f"{m.key}_hi"] = iv.estimate, iv.low, iv.high
    return out


def paper_table(stats: pd.DataFrame, boot: BootstrapConfig, methods=METHODS) -> pd.DataFrame:
    """Per method: mean and interval over seeds of each metric, the paper's value beside it."""
    rows = []
    for method in methods:
        sub = stats[stats["method"] == method]
        row = {"method": method, "label": METHOD_LABELS.get(method, method)}
        row.update(_summarize(sub, METRICS, boot))
        for m in METRICS:
            row[f"paper_{m.key}"] = PAPER_VALUES.get(method, {}).get(m.key, float("nan"))
        rows.append(row)
    extra = sorted(set(stats["method"].dropna()) - set(methods))
    for method in extra:
        sub = stats[stats["method"] == method]
        row = {"method": method, "label": METHOD_LABELS.get(method, method)}
        row.update(_summarize(sub, METRICS, boot))
        rows.append(row)
    cols = ["method", "label", "n_seeds", "seeds"]
    for m in METRICS:
        cols += [m.key, f"{m.key}_lo", f"{m.key}_hi"]
        if m.key in PAPER_VALUES["dqn"]:  # the paper gives no collision distance
            cols.append(f"paper_{m.key}")
    return pd.DataFrame(rows).reindex(columns=cols)


def ablation_table(
    stats: pd.DataFrame, boot: BootstrapConfig, rewards=REWARDS, rules=("on", "off")
) -> pd.DataFrame:
    """Every reward variant x rule filter on/off; a combination without runs stays a row."""
    rows = []
    seen = set()
    keys = [(r, f) for r in rewards for f in rules]
    extra = sorted(
        {(r, f) for r, f in zip(stats["reward"], stats["rules"], strict=True)} - set(keys),
        key=str,
    )
    for reward, rule in [*keys, *extra]:
        sub = stats[(stats["reward"] == reward) & (stats["rules"] == rule)]
        methods = sorted(set(sub["method"].dropna())) or [None]
        for method in methods:
            msub = sub if method is None else sub[sub["method"] == method]
            if (reward, rule, method) in seen:
                continue
            seen.add((reward, rule, method))
            row = {"reward": reward, "rules": rule, "method": method or ""}
            row["source"] = ",".join(sorted(set(msub["experiment"].dropna())))
            row.update(_summarize(msub, ABLATION_METRICS, boot))
            rows.append(row)
    cols = ["reward", "rules", "method", "source", "n_seeds", "seeds"]
    for m in ABLATION_METRICS:
        cols += [m.key, f"{m.key}_lo", f"{m.key}_hi"]
    return pd.DataFrame(rows).reindex(columns=cols)


@dataclass(frozen=True)
class Comparison:
    """rule_dqn minus dqn on each metric, and a one-line verdict."""

    paired: bool
    n: int
    diffs: dict[str, Interval]
    line: str


def compare_rule_dqn(stats: pd.DataFrame, boot: BootstrapConfig) -> Comparison:
    """Does rule-based DQN beat DQN? Judged on safety rate, the paper's headline metric.

    Paired by seed when the same seeds exist for both methods (differences of seed-matched
    runs), otherwise each method is resampled on its own.
    """
    a = stats[stats["method"] == "rule_dqn"].groupby("seed").first()
    b = stats[stats["method"] == "dqn"].groupby("seed").first()
    if a.empty or b.empty:
        missing = " and ".join(m for m, d in (("rule_dqn", a), ("dqn", b)) if d.empty)
        line = f"Rule-based DQN vs DQN: not computed, no finished test runs for {missing}."
        return Comparison(False, 0, {}, line)
    common = sorted(set(a.index) & set(b.index))
    paired = len(common) >= 2 or (len(common) >= 1 and len(a) == len(b) == 1)
    diffs = {}
    for m in METRICS:
        if paired:
            iv = paired_difference_ci(a.loc[common, m.key], b.loc[common, m.key], **boot.kwargs())
        else:
            iv = unpaired_difference_ci(a[m.key], b[m.key], **boot.kwargs())
        diffs[m.key] = iv
    s = diffs["safety_rate"]
    if s.n == 0 or math.isnan(s.estimate):
        verdict = "undetermined (no safety data)"
    elif s.low > 0:
        verdict = "yes: rule-based DQN is safer than DQN"
    elif s.high < 0:
        verdict = "no: DQN is safer than rule-based DQN"
    else:
        verdict = "not resolved: the interval of the safety-rate difference contains 0"
    how = (
        f"paired by seed, n={len(common)}"
        if paired
        else (f"unpaired, n={len(a)} vs {len(b)} seeds")
    )
    pct = int(round(boot.confidence * 100))
    parts = []
    for m in METRICS:
        iv = diffs[m.key]
        d = m.digits
        parts.append(f"{m.label} {iv.estimate:+.{d}f} [{iv.low:+.{d}f}, {iv.high:+.{d}f}]")
    line = (
        f"Does rule-based DQN beat DQN? {verdict[0].upper() + verdict[1:]} "
        f"(rule_dqn - dqn, mean and {pct}% bootstrap interval, {how}: " + "; ".join(parts) + ")."
    )
    if (paired and len(common) < 2) or (not paired and min(len(a), len(b)) < 2):
        line += " With a single seed the interval has zero width and says nothing about spread."
    return Comparison(paired, len(common) if paired else int(min(len(a), len(b))), diffs, line)


def _fmt(value: float, digits: int) -> str:
    return (
        ""
        if value is None or (isinstance(value, float) and math.isnan(value))
        else (f"{value:.{digits}f}")
    )


def cell(row, m: Metric) -> str:
    """'mean [low, high]', or NO_RUNS when the group has no seed."""
    if not row.get("n_seeds"):
        return NO_RUNS
    est = row.get(m.key)
    if est is None or (isinstance(est, float) and np.isnan(est)):
        return "n/a"
    lo, hi = row.get(f"{m.key}_lo"), row.get(f"{m.key}_hi")
    return f"{_fmt(est, m.digits)} [{_fmt(lo, m.digits)}, {_fmt(hi, m.digits)}]"


# As printed in the paper (so 36.20 keeps its trailing zero).
PAPER_TEXT = {
    "dqn": {"avg_speed_mph": "46", "lane_changes": "36.20", "safety_rate": "0.2"},
    "rule_dqn": {"avg_speed_mph": "47", "lane_changes": "8.80", "safety_rate": "0.8"},
}


def paper_cell(row, m: Metric) -> str:
    return PAPER_TEXT.get(row.get("method"), {}).get(m.key, "—")


def paper_display(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """Header and string rows for the paper table (shared by Markdown, LaTeX and HTML)."""
    header = ["Method", "Seeds"]
    for m in METRICS:
        header.append(m.label)
        if m.key in PAPER_VALUES["dqn"]:
            header.append("Paper")
    rows = []
    for row in table.to_dict("records"):
        out = [row["label"], str(row["n_seeds"] or 0)]
        for m in METRICS:
            out.append(cell(row, m))
            if m.key in PAPER_VALUES["dqn"]:
                out.append(paper_cell(row, m))
        rows.append(out)
    return header, rows


def ablation_display(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["Reward", "Rule filter", "Method", "Source", "Seeds"]
    header += [m.label for m in ABLATION_METRICS]
    rows = []
    for row in table.to_dict("records"):
        out = [
            row["reward"],
            row["rules"],
            METHOD_LABELS.get(row["method"], row["method"]) or "—",
            row.get("source") or "—",
            str(row["n_seeds"] or 0),
        ]
        out += [cell(row, m) for m in ABLATION_METRICS]
        rows.append(out)
    return header, rows


def per_seed_display(stats: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """Per test run (= per seed): the numbers the table's bootstrap resamples, with run ids."""
    header = ["Method", "Run", "Seed", "Episodes", *[m.label for m in METRICS]]
    rows = []
    order = {m: i for i, m in enumerate(METHODS)}
    ranked = stats.assign(_o=stats["method"].map(lambda m: order.get(m, len(order))))
    for row in ranked.sort_values(["_o", "seed"]).to_dict("records"):
        out = [METHOD_LABELS.get(row["method"], row["method"]), row["run_id"], str(row["seed"])]
        out.append(str(row["n_episodes"]))
        out += [_fmt(row[m.key], m.digits) or "n/a" for m in METRICS]
        rows.append(out)
    return header, rows


def to_markdown(header: list[str], rows: list[list[str]]) -> str:
    def esc(s: str) -> str:
        return str(s).replace("|", "\\|")

    lines = [
        "| " + " | ".join(esc(h) for h in header) + " |",
        "| " + " | ".join("---" for _ in header) + " |",
    ]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


_TEX_ESCAPES = {
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "\\": r"\textbackslash{}",
    "—": "---",
}


def tex_escape(s: str) -> str:
    return "".join(_TEX_ESCAPES.get(ch, ch) for ch in str(s))


def to_latex(header: list[str], rows: list[list[str]], caption: str, label: str) -> str:
    """A booktabs table; brackets stay as printed so the interval reads the same as in Markdown."""
    spec = "l" + "r" * (len(header) - 1)
    lines = [
        r"\begin{table}[ht]",
        r"\centering",
        r"\small",
        rf"\caption{{{tex_escape(caption)}}}",
        rf"\label{{{label}}}",
        rf"\begin{{tabular}}{{{spec}}}",
        r"\toprule",
        " & ".join(tex_escape(h) for h in header) + r" \\",
        r"\midrule",
    ]
    lines += [" & ".join(tex_escape(c) for c in r) + r" \\" for r in rows]
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"
