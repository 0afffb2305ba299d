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
from lcbench.report.robust import iqm_over_episodes, iqm_over_runs, poi_interval


@dataclass(frozen=True)
class Metric:
    """`better`: +1 when higher is better, -1 when lower is (what "improves" means)."""

    key: str
    label: str
    digits: int
    better: int = +1


METRICS = (
    Metric("avg_speed_mph", "Average speed (MPH)", 1),
    Metric("lane_changes", "Lane changes / episode", 2, better=-1),
    Metric("safety_rate", "Safety rate", 2),
    Metric("collisions_per_100km", "Collisions / 100 km", 2, better=-1),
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


def _per_100km(a: np.ndarray) -> np.ndarray:
    collisions, metres = a[0].sum(axis=-1), a[1].sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(metres > 0, collisions / metres * 100_000.0, np.nan)


# A run's score on each table metric from its test episodes: the per-episode metrics it needs
# and how an (inputs, ..., episodes) array of them reduces over its last axis. per_run_stats
# and the IQM's resampling of episodes (robust_table) both reduce with these.
EPISODE_SCORES = {
    "avg_speed_mph": (("avg_speed_mph",), lambda a: a[0].mean(axis=-1)),
    "lane_changes": (("lane_changes",), lambda a: a[0].mean(axis=-1)),
    "safety_rate": (("collisions",), lambda a: (a[0] == 0).mean(axis=-1)),
    "collisions_per_100km": (("collisions", "distance_m"), _per_100km),
}


def episode_inputs(ep: pd.DataFrame, key: str) -> np.ndarray:
    """The (inputs, episodes) array behind metric `key` of one run: the episodes that logged
    every input (none: shape (inputs, 0))."""
    columns, _ = EPISODE_SCORES[key]
    if not all(c in ep.columns for c in columns):
        return np.empty((len(columns), 0))
    values = ep[list(columns)].astype(float).dropna()
    return values.to_numpy().T


def episode_score(ep: pd.DataFrame, key: str) -> float:
    inputs = episode_inputs(ep, key)
    return float(EPISODE_SCORES[key][1](inputs)) if inputs.shape[-1] else float("nan")


def source_run_id(run: dict) -> str:
    """The id a run was made with (data.load_runs): the same in every store it is imported
    into, so that a report rebuilt from the archive names the runs as the original does."""
    source = run.get("source_run_id")
    return run["run_id"] if source is None or pd.isna(source) else source


def with_source_ids(stats: pd.DataFrame) -> pd.DataFrame:
    """`per_run_stats` as written out: `run_id` is the id the run was made with."""
    return stats.assign(run_id=stats["source_run_id"]).drop(columns="source_run_id")


def per_run_stats(data: RunData, runs: pd.DataFrame) -> pd.DataFrame:
    """One row per test run: its episodes reduced to the table's metrics.

    Falls back to the run's summary metrics where the per-episode history is missing.
    """
    cols = ["run_id", "source_run_id", "experiment", "method", "reward", "rules", "seed"]
    cols += ["n_episodes", *(m.key for m in ABLATION_METRICS)]
    rows = []
    for run in runs.to_dict("records"):
        ep = data.episodes_of([run["run_id"]])
        row = {k: run[k] for k in ("run_id", "experiment", "method", "reward", "rules", "seed")}
        row["source_run_id"] = source_run_id(run)
        row["n_episodes"] = len(ep)

        for key in EPISODE_SCORES:
            row[key] = episode_score(ep, key)
            if math.isnan(row[key]) and key in _SUMMARY_KEY:
                row[key] = _summary(run, _SUMMARY_KEY[key])
        chain = ep.get("chain_collisions", pd.Series(dtype=float)).astype(float)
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


_SUMMARY_KEY = {col: key for key, col in _SUMMARY_OF.items()}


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


def robust_table(
    data: RunData, stats: pd.DataFrame, boot: BootstrapConfig, methods=METHODS
) -> pd.DataFrame:
    """Per method and metric, Agarwal et al.'s interquartile mean over seeds of the runs' scores
    (`_iqm`), its stratified bootstrap interval over seeds (`_iqm_lo`/`_hi`: runs resampled) and
    over episodes (`_iqm_ep_lo`/`_hi`: each run's test laps resampled within the run)."""
    rows = []
    for method in [*methods, *sorted(set(stats["method"].dropna()) - set(methods))]:
        sub = stats[stats["method"] == method]
        row = {"method": method, "label": METHOD_LABELS.get(method, method)}
        row["n_seeds"] = int(sub["seed"].nunique()) if len(sub) else 0
        for m in METRICS:
            runs = iqm_over_runs(sub[m.key].to_numpy(dtype=float), **boot.kwargs())
            laps = [episode_inputs(data.episodes_of([rid]), m.key) for rid in sub["run_id"]]
            episodes = iqm_over_episodes(laps, EPISODE_SCORES[m.key][1], **boot.kwargs())
            row[f"{m.key}_iqm"], row[f"{m.key}_iqm_lo"] = runs.estimate, runs.low
            row[f"{m.key}_iqm_hi"] = runs.high
            row[f"{m.key}_iqm_ep_lo"], row[f"{m.key}_iqm_ep_hi"] = episodes.low, episodes.high
        rows.append(row)
    return pd.DataFrame(rows)


IMPROVEMENT_COLUMNS = ["metric", "label", "better", "poi", "poi_lo", "poi_hi", "n", "n_baseline"]


def improvement(
    stats: pd.DataFrame, boot: BootstrapConfig, method="rule_dqn", baseline="dqn"
) -> pd.DataFrame:
    """Per metric, the probability that a seed of `method` improves on a seed of `baseline`
    (higher, or lower where lower is better; ties half) with its stratified bootstrap interval
    (each method's seeds resampled on their own)."""
    a = stats[stats["method"] == method].groupby("seed").first()
    b = stats[stats["method"] == baseline].groupby("seed").first()
    rows = []
    for m in METRICS:
        x = a[m.key].to_numpy(dtype=float) if len(a) else np.array([])
        y = b[m.key].to_numpy(dtype=float) if len(b) else np.array([])
        iv = poi_interval(x, y, sign=m.better, **boot.kwargs())
        better = "higher" if m.better > 0 else "lower"
        rows.append([m.key, m.label, better, iv.estimate, iv.low, iv.high, len(x), len(y)])
    return pd.DataFrame(rows, columns=IMPROVEMENT_COLUMNS)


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


def _bounds(low, high, digits: int) -> str:
    return f"[{_fmt(low, digits) or 'n/a'}, {_fmt(high, digits) or 'n/a'}]"


def robust_display(
    table: pd.DataFrame, poi: pd.DataFrame, method="rule_dqn", baseline="dqn"
) -> tuple[list[str], list[list[str]]]:
    """Per method 'IQM [over seeds] [over episodes]' per metric, then one line of the
    probability that `method` improves on `baseline`, per metric."""
    header = ["Method", "Seeds", *[m.label for m in METRICS]]
    rows = []
    for row in table.to_dict("records"):
        out = [row["label"], str(row["n_seeds"] or 0)]
        for m in METRICS:
            if not row["n_seeds"]:
                out.append(NO_RUNS)
                continue
            k, d = m.key, m.digits
            out.append(
                f"{_fmt(row[f'{k}_iqm'], d)} {_bounds(row[f'{k}_iqm_lo'], row[f'{k}_iqm_hi'], d)}"
                f" {_bounds(row[f'{k}_iqm_ep_lo'], row[f'{k}_iqm_ep_hi'], d)}"
            )
        rows.append(out)
    names = [METHOD_LABELS.get(x, x) for x in (method, baseline)]
    line = [f"P({names[0]} better than {names[1]})"]
    by_metric = poi.set_index("metric")
    first = by_metric.iloc[0] if len(by_metric) else None
    line.append(f"{first['n']} vs {first['n_baseline']}" if first is not None else "0 vs 0")
    for m in METRICS:
        p = by_metric.loc[m.key] if m.key in by_metric.index else None
        if p is None or np.isnan(p["poi"]):
            line.append(NO_RUNS)
        else:
            line.append(f"{p['poi']:.2f} {_bounds(p['poi_lo'], p['poi_hi'], 2)}")
    rows.append(line)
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
        out = [METHOD_LABELS.get(row["method"], row["method"]), source_run_id(row)]
        out.append(str(row["seed"]))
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
