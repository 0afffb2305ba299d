"""The report's figures, drawn with matplotlib's Agg backend (no display needed).

Every curve is a mean over seeds with the min-max range over seeds shaded, so a reader sees
both the typical run and how much seeds disagree. A figure without data still gets written,
saying so in its own text, so the page never shows a stale image.
"""

from __future__ import annotations

import warnings

import matplotlib

matplotlib.use("Agg")

from pathlib import Path  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from lcbench.names import METHOD_LABELS, METHODS, REWARDS  # noqa: E402
from lcbench.report.data import RunData  # noqa: E402

COLORS = {
    "dqn": "#d62728",
    "rule_dqn": "#1f77b4",
    "rules_only": "#2ca02c",
    "keep_lane": "#7f7f7f",
    "mobil": "#9467bd",
}
# The report's figure "Frequency of lane changes": training mean 64.1, testing about 10.
REPORT_TRAIN_MEAN, REPORT_TEST_MEAN = 64.1, 10.0

plt.rcParams.update({"font.size": 11, "axes.grid": True, "grid.alpha": 0.3, "figure.dpi": 100})


# Line styles as well as colours, so overlapping curves and greyscale prints stay readable.
STYLES = {"dqn": "-", "rule_dqn": "--", "rules_only": "-.", "keep_lane": ":", "mobil": "-"}


def _color(method: str) -> str:
    return COLORS.get(method, "#8c564b")


def seed_matrix(data: RunData, runs: pd.DataFrame, metric: str, first: int | None = None):
    """Seeds x episodes array of one metric (episode = position in step order), NaN-padded."""
    series = []
    for run_id in runs["run_id"]:
        ep = data.episodes_of([run_id])
        if metric not in ep.columns:
            continue
        vals = ep.sort_values("step")[metric].to_numpy(dtype=float)
        series.append(vals[:first] if first else vals)
    if not series:
        return np.empty((0, 0))
    width = max(len(s) for s in series)
    out = np.full((len(series), width), np.nan)
    for i, s in enumerate(series):
        out[i, : len(s)] = s
    return out


def _band(ax, x, mat, method, label, marker=None):
    with warnings.catch_warnings():
        # A seed with fewer episodes leaves all-NaN columns; those points are simply not drawn.
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(mat, axis=0)
        lo, hi = np.nanmin(mat, axis=0), np.nanmax(mat, axis=0)
    n = mat.shape[0]
    color = _color(method)
    ax.plot(
        x,
        mean,
        color=color,
        ls=STYLES.get(method, "-"),
        marker=marker,
        ms=4,
        lw=1.8,
        label=f"{label} (n={n} seeds)",
    )
    if n > 1:
        ax.fill_between(x, lo, hi, color=color, alpha=0.18, lw=0)


def _no_data(ax, text: str):
    ax.text(
        0.5,
        0.5,
        text,
        ha="center",
        va="center",
        transform=ax.transAxes,
        fontsize=12,
        color="#555555",
        wrap=True,
    )


def _methods_present(data: RunData, stage: str, experiment, reward, methods) -> list[str]:
    runs = data.select(stage, experiment=experiment, reward=reward)
    present = set(runs["method"].dropna())
    return [m for m in methods if m in present] + sorted(present - set(methods))


def lane_changes_train_test(
    data: RunData,
    path: Path,
    *,
    experiment,
    reward="paper",
    n_train: int = 10,
    methods=METHODS,
) -> Path:
    """The report's figure: lane changes in the first training episodes and in the test."""
    fig, (ax_tr, ax_te) = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    drawn = False
    for ax, stage, first in ((ax_tr, "train", n_train), (ax_te, "test", None)):
        for method in _methods_present(data, stage, experiment, reward, methods):
            runs = data.select(stage, experiment=experiment, reward=reward, method=method)
            mat = seed_matrix(data, runs, "lane_changes", first)
            if mat.size == 0:
                continue
            x = np.arange(1, mat.shape[1] + 1)
            _band(ax, x, mat, method, METHOD_LABELS.get(method, method), marker="o")
            drawn = True
    ax_tr.axhline(
        REPORT_TRAIN_MEAN,
        color="k",
        ls="--",
        lw=1,
        label=f"report: training mean {REPORT_TRAIN_MEAN}",
    )
    ax_te.axhline(
        REPORT_TEST_MEAN, color="k", ls=":", lw=1, label=f"report: test mean ≈{REPORT_TEST_MEAN:g}"
    )
    ax_tr.set_title(f"Training, first {n_train} episodes")
    ax_te.set_title("Testing (greedy policy)")
    for ax in (ax_tr, ax_te):
        ax.set_xlabel("episode")
        ax.set_ylim(bottom=0, top=max(ax.get_ylim()[1], REPORT_TRAIN_MEAN) * 1.25)
        ax.legend(fontsize=8, loc="upper right", ncol=2)
    ax_tr.set_ylabel("lane changes per episode")
    for ax in (ax_tr, ax_te):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if not drawn:
        _no_data(ax_tr, f"no FINISHED '{experiment}' runs in MLflow")
    fig.suptitle("Frequency of lane changes (line: mean over seeds, band: min-max over seeds)")
    fig.tight_layout()
    return save_figure(fig, path)


def lane_change_means(
    data: RunData, *, experiment, reward="paper", n_train: int = 10, methods=METHODS
) -> str:
    """One sentence with the numbers behind the figure, next to the report's 64.1 and ~10."""
    parts = []
    for method in methods:
        vals = []
        for stage, first in (("train", n_train), ("test", None)):
            runs = data.select(stage, experiment=experiment, reward=reward, method=method)
            mat = seed_matrix(data, runs, "lane_changes", first)
            vals.append(float(np.nanmean(mat)) if mat.size and np.isfinite(mat).any() else None)
        if vals == [None, None]:
            continue
        tr, te = (f"{v:.1f}" if v is not None else "n/a" for v in vals)
        parts.append(f"{METHOD_LABELS.get(method, method)} {tr} / {te}")
    if not parts:
        return "No lane-change data to average."
    return (
        f"Mean lane changes per episode, first (up to) {n_train} training episodes / test "
        "episodes, "
        f"over seeds: {'; '.join(parts)} (the report: {REPORT_TRAIN_MEAN} / about "
        f"{REPORT_TEST_MEAN:g}, rule-based DQN, one seed)."
    )


TRAIN_PANELS = (
    ("lane_changes", "lane changes per episode"),
    ("avg_speed_mph", "average speed (MPH)"),
    ("collisions", "collisions per episode"),
    ("return", "episode return"),
)


def training_curves(
    data: RunData, path: Path, *, experiment, reward="paper", methods=METHODS
) -> Path:
    """Lane changes, speed, collisions and return over all training episodes, seed bands."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
    present = _methods_present(data, "train", experiment, reward, methods)
    for ax, (metric, label) in zip(axes.ravel(), TRAIN_PANELS, strict=True):
        drawn = False
        for method in present:
            runs = data.select("train", experiment=experiment, reward=reward, method=method)
            mat = seed_matrix(data, runs, metric)
            if mat.size == 0:
                continue
            _band(
                ax,
                np.arange(1, mat.shape[1] + 1),
                mat,
                method,
                METHOD_LABELS.get(method, method),
            )
            drawn = True
        ax.set_ylabel(label)
        ax.set_title(label[0].upper() + label[1:])
        if drawn:
            ax.legend(fontsize=8)
        else:
            _no_data(ax, f"no '{metric}' in FINISHED '{experiment}' training runs")
    for ax in axes[1]:
        ax.set_xlabel("training episode")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle("Training curves (line: mean over seeds, band: min-max over seeds)")
    fig.tight_layout()
    return save_figure(fig, path)


def reward_ablation(
    table: pd.DataFrame, path: Path, metrics, rewards=REWARDS, confidence: float = 0.95
) -> Path:
    """Grouped bars per reward variant, filter on vs off, with the bootstrap interval."""
    n = len(metrics)
    ncols = 3
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(15, 4.4 * nrows))
    axes = np.atleast_1d(axes).ravel()
    order = [r for r in rewards if r in set(table["reward"])] + sorted(
        set(table["reward"]) - set(rewards)
    )
    x = np.arange(len(order))
    width = 0.38
    any_data = bool((table["n_seeds"].fillna(0) > 0).any()) if len(table) else False
    styles = {"on": ("#1f77b4", "rule filter on"), "off": ("#d62728", "rule filter off")}
    for ax, m in zip(axes, metrics, strict=False):
        for k, (rule, (color, label)) in enumerate(styles.items()):
            sub = table[(table["rules"] == rule) & (table["n_seeds"].fillna(0) > 0)]
            sub = sub.groupby("reward").first().reindex(order)
            est = sub[m.key].to_numpy(dtype=float)
            lo = est - sub[f"{m.key}_lo"].to_numpy(dtype=float)
            hi = sub[f"{m.key}_hi"].to_numpy(dtype=float) - est
            xs = x + (k - 0.5) * width
            ax.bar(
                xs,
                np.nan_to_num(est),
                width,
                color=color,
                alpha=0.85,
                label=label,
                yerr=np.nan_to_num(np.vstack([lo, hi])),
                capsize=3,
            )
            for xi, e in zip(xs, est, strict=True):
                if np.isnan(e):
                    ax.text(
                        xi,
                        0,
                        "no runs",
                        rotation=90,
                        ha="center",
                        va="bottom",
                        fontsize=7,
                        color="#555555",
                    )
        ax.set_xticks(x, order, rotation=30, ha="right")
        ax.set_xlabel("reward variant")
        ax.set_ylabel(m.label)
        ax.set_ylim(bottom=0)
        ax.set_title(m.label)
        values = table.loc[table["n_seeds"].fillna(0) > 0, m.key].dropna()
        if len(values) and (values == 0).all():
            ax.text(0.5, 0.5, "0 in every run", transform=ax.transAxes, ha="center", fontsize=11)
        if len(axes) == n:  # no spare panel for the shared legend
            ax.legend(fontsize=8)
    for ax in axes[n:]:
        ax.axis("off")
    if len(axes) > n:
        handles, labels = axes[0].get_legend_handles_labels()
        axes[n].legend(handles, labels, loc="upper left", fontsize=11, frameon=False)
        axes[n].text(
            0.05,
            0.45,
            "bar: mean over seeds\nerror bar: bootstrap interval over seeds\n"
            "'no runs': no FINISHED test run\nfor that variant and filter setting",
            transform=axes[n].transAxes,
            fontsize=11,
            va="center",
        )
    if not any_data:
        fig.text(
            0.5,
            0.5,
            "no FINISHED reward-ablation runs in MLflow",
            ha="center",
            va="center",
            fontsize=16,
            color="#aa0000",
        )
    fig.suptitle(
        f"Reward ablation: mean over seeds, error bar = {confidence:.0%} bootstrap interval "
        "over seeds"
    )
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


VERDICT_COLORS = {
    "holds": "#8fd19e",
    "reversed": "#f4a3a3",
    "not resolved": "#e8e8e8",
    "no runs": "#ffffff",
}


def claims_matrix(matrix: pd.DataFrame, path: Path, worlds: list[str], claims) -> Path:
    """Worlds x claims: each cell coloured by its verdict, with the paired difference."""
    fig, ax = plt.subplots(figsize=(3.0 + 2.6 * len(claims), 1.2 + 0.75 * max(len(worlds), 1)))
    ax.set_xlim(0, len(claims))
    ax.set_ylim(0, max(len(worlds), 1))
    ax.invert_yaxis()
    ax.grid(False)
    for i, world in enumerate(worlds):
        sub = matrix[matrix["world"] == world].set_index("claim")
        for j, claim in enumerate(claims):
            row = sub.loc[claim.key] if claim.key in sub.index else None
            verdict = row["verdict"] if row is not None else "no runs"
            ax.add_patch(
                plt.Rectangle((j, i), 1, 1, color=VERDICT_COLORS[verdict], ec="white", lw=2)
            )
            text = verdict
            if row is not None and verdict != "no runs":
                d = claim.digits
                text += f"\n{row['difference']:+.{d}f} [{row['low']:+.{d}f}, {row['high']:+.{d}f}]"
            ax.text(j + 0.5, i + 0.5, text, ha="center", va="center", fontsize=8.5)
    ax.set_xticks(np.arange(len(claims)) + 0.5, [f"{c.key}\n{_wrap(c.text)}" for c in claims])
    ax.set_yticks(np.arange(len(worlds)) + 0.5, worlds)
    ax.xaxis.tick_top()
    ax.tick_params(length=0, labelsize=8.5)
    if not len(matrix) or (matrix["verdict"] == "no runs").all():
        ax.text(
            len(claims) / 2,
            len(worlds) / 2,
            "no FINISHED runs in these worlds",
            ha="center",
            color="#aa0000",
            fontsize=14,
        )
    fig.suptitle(
        "The paper's claims per world: paired difference over seeds [95% bootstrap]",
        y=0.02,
        va="bottom",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return save_figure(fig, path)


def _wrap(text: str, width: int = 24) -> str:
    words, lines, line = text.split(), [], ""
    for w in words:
        if len(line) + len(w) + 1 > width and line:
            lines.append(line)
            line = w
        else:
            line = f"{line} {w}".strip()
    return "\n".join([*lines, line])


def world_deltas(
    table: pd.DataFrame,
    path: Path,
    metrics,
    reference: str = "default",
    title: str = "Each option alone",
    confidence: float = 0.95,
) -> Path:
    """Per metric, each world's paired difference to the reference world, per method, with
    its bootstrap interval: what each option moves on its own."""
    worlds = [w for w in dict.fromkeys(table["world"]) if w != reference] if len(table) else []
    fig, axes = plt.subplots(
        1, len(metrics), figsize=(4.2 * len(metrics), 1.5 + 0.42 * max(len(worlds), 1)), sharey=True
    )
    axes = np.atleast_1d(axes)
    y = np.arange(len(worlds))
    methods = [m for m in ("dqn", "rule_dqn") if len(table) and m in set(table["method"])]
    for ax, m in zip(axes, metrics, strict=True):
        for k, method in enumerate(methods):
            sub = table[table["method"] == method].set_index("world").reindex(worlds)
            est = sub[f"{m.key}_delta"].to_numpy(float)
            lo = est - sub[f"{m.key}_delta_lo"].to_numpy(float)
            hi = sub[f"{m.key}_delta_hi"].to_numpy(float) - est
            ax.errorbar(
                est,
                y + (k - 0.5) * 0.3,
                xerr=np.nan_to_num(np.vstack([lo, hi])),
                fmt="o",
                color=_color(method),
                label=METHOD_LABELS.get(method, method),
                capsize=3,
            )
        ax.axvline(0, color="#555555", lw=1)
        ax.set_title(f"Δ {m.label}", fontsize=10)
    axes[0].set_yticks(y, worlds)
    axes[0].invert_yaxis()
    if methods:
        axes[-1].legend(fontsize=8, loc="lower right")
    else:
        _no_data(axes[0], "no FINISHED runs of these worlds")
    fig.suptitle(
        f"{title}: difference to the {reference} world, paired by seed "
        f"(point: mean, bar: {confidence:.0%} bootstrap interval)",
        fontsize=11,
    )
    fig.tight_layout()
    return save_figure(fig, path)


def calibration(table: pd.DataFrame, path: Path, methods=("keep_lane", "rules_only", "mobil")):
    """Each baseline's test speed against traffic density, one panel per desired-speed range,
    solid where the traffic yields to the ego, dashed where it does not."""
    ranges = sorted(set(table["speed_range"])) if len(table) else []
    fig, axes = plt.subplots(
        1, max(len(ranges), 1), figsize=(5 * max(len(ranges), 1), 4), sharey=True
    )
    axes = np.atleast_1d(axes)
    for ax, speeds in zip(axes, ranges, strict=False):
        for method in methods:
            for sees, ls in (("True", "-"), ("False", "--")):
                sub = table[(table["speed_range"] == speeds) & (table["method"] == method)]
                sub = sub[sub["sees_ego"].astype(str) == sees].sort_values("density")
                if sub.empty:
                    continue
                label = (
                    f"{METHOD_LABELS.get(method, method)}{'' if sees == 'True' else ' (no yield)'}"
                )
                ax.plot(
                    sub["density"],
                    sub["avg_speed_mph"],
                    ls=ls,
                    marker="o",
                    color=_color(method),
                    label=label,
                )
        ax.axhline(47.0, color="#555555", lw=1, ls=":")
        ax.set_title(f"desired speeds {speeds}", fontsize=10)
        ax.set_xlabel("traffic density (vehicles / km / lane)")
    axes[0].set_ylabel("test speed (MPH)")
    if ranges:
        axes[0].text(
            0.02,
            0.03,
            "dotted: the paper's rule-based DQN, 47 MPH",
            transform=axes[0].transAxes,
            fontsize=8,
        )
        axes[-1].legend(fontsize=7)
    else:
        _no_data(axes[0], "no FINISHED calibration runs")
    fig.suptitle("Calibration: what the baselines reach in each traffic setting", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, path)


def transfer(table: pd.DataFrame, path: Path, metrics, labels, confidence: float = 0.95) -> Path:
    """Per metric, each (direction, method): its test mean in the traffic it trained in (circle)
    and in the other traffic (square), each with its bootstrap interval over the paired seeds;
    `labels` names a row of the table by its direction."""
    rows = table.to_dict("records") if len(table) else []
    fig, axes = plt.subplots(
        1, len(metrics), figsize=(4.2 * len(metrics), 1.6 + 0.45 * max(len(rows), 1)), sharey=True
    )
    axes = np.atleast_1d(axes)
    y = np.arange(len(rows))
    for ax, m in zip(axes, metrics, strict=True):
        for i, row in enumerate(rows):
            color = _color(row["method"])
            points = []
            for side, marker, fill in (("home", "o", "white"), ("away", "s", color)):
                key = f"{m.key}_{side}"
                est, lo, hi = (row.get(k, np.nan) for k in (key, f"{key}_lo", f"{key}_hi"))
                points.append(est)
                ax.errorbar(
                    [est],
                    [i],
                    xerr=np.nan_to_num([[est - lo], [hi - est]]),
                    fmt=marker,
                    color=color,
                    mfc=fill,
                    capsize=3,
                )
            ax.plot(points, [i, i], color=color, lw=1, alpha=0.6)
        ax.set_title(m.label, fontsize=10)
    axes[0].set_yticks(
        y, [f"{METHOD_LABELS.get(r['method'], r['method'])}, {labels(r)}" for r in rows]
    )
    axes[0].invert_yaxis()
    if rows and any(r["n_seeds"] for r in rows):
        own = {"marker": "o", "mfc": "white", "label": "own traffic"}
        handles = [
            plt.Line2D([], [], color="#333333", ls="", **style)
            for style in (own, {"marker": "s", "label": "other traffic"})
        ]
        axes[-1].legend(handles=handles, fontsize=8, loc="lower right")
    else:
        _no_data(axes[0], "no FINISHED transfer test runs")
    fig.suptitle(
        "Transfer between simulators: test metrics in the traffic a policy trained in and in "
        f"the other (mean over seeds, bar: {confidence:.0%} bootstrap interval)",
        fontsize=11,
    )
    fig.tight_layout()
    return save_figure(fig, path)
