"""The report stage: MLflow runs in, tables, figures and one HTML page out.

Everything is read from MLflow (never from files other stages wrote), so the same call works
against the project's SQLite store or a shared tracking server. Missing data is written as
missing: a method or reward variant without FINISHED runs is a "no runs" row, not a guess.
"""

from __future__ import annotations

import datetime as _dt
import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import pandas as pd
from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.config import check_name
from lcbench.errors import ConfigError
from lcbench.names import ABLATION_EXPERIMENT_TAG, METHODS, REPORT_STAGE, REWARDS, TAGS
from lcbench.report import figures
from lcbench.report.bootstrap import range_only_sizes
from lcbench.report.claims import (
    CLAIMS,
    calibration_display,
    calibration_table,
    claims_display,
    claims_matrix,
    world_display,
    world_table,
)
from lcbench.report.clip import fetch_clip
from lcbench.report.compute import INTRO as COMPUTE_INTRO
from lcbench.report.compute import compute_display, compute_markdown, compute_table
from lcbench.report.data import REPO_ROOT, RunData, load_runs, package_versions
from lcbench.report.html import Section, render_page
from lcbench.report.tables import (
    ABLATION_METRICS,
    METRICS,
    BootstrapConfig,
    Comparison,
    ablation_display,
    ablation_table,
    compare_rule_dqn,
    improvement,
    paper_display,
    paper_table,
    per_run_stats,
    per_seed_display,
    robust_display,
    robust_table,
    to_latex,
    to_markdown,
    with_source_ids,
)
from lcbench.report.transfer import (
    Direction,
    direction_label,
    transfer_display,
    transfer_table,
)
from lcbench.tracking import retry
from lcbench.tracking.store import describe_store

log = logging.getLogger(__name__)


@dataclass
class GifConfig:
    """The test-lap clip: whose test run's GIF to show (the lowest seed's)."""

    enabled: bool = True
    method: str = "rule_dqn"


@dataclass
class ReportConfig:
    """What to read and where to write; `pipelines/report.py` fills it from conf/report.yaml."""

    tracking_uri: str | None = None
    out_dir: str = str(REPO_ROOT / "reports")
    # Shorthand, named as in the train config: experiment_name=smoke reads both tables from
    # the smoke sweep (`experiment` itself is a config group of conf/, so Hydra reserves it).
    experiment_name: str | None = None
    mlflow_experiments: list[str] | None = None
    paper_experiment: str = "paper_table"
    paper_reward: str = "paper"
    ablation_experiment: str = "reward_ablation"
    ablation_fill_from: list[str] = field(default_factory=lambda: ["paper_table"])
    ablation_methods: list[str] = field(default_factory=lambda: ["dqn", "rule_dqn"])
    rewards: list[str] = field(default_factory=lambda: list(REWARDS))
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    train_episodes_in_figure: int = 10
    # The claims matrix and the one-at-a-time table: worlds (conf/world/) found by their tag
    # in these experiments' test runs (the default world's runs are the paper table's).
    claims_experiments: list[str] = field(
        default_factory=lambda: ["paper_table", "claims", "claims_code", "one_at_a_time"]
    )
    claims_worlds: list[str] = field(
        default_factory=lambda: [
            "default",
            "calibrated",
            "no_yield",
            "struck_stay",
            "original_code",
            "sumo",
        ]
    )
    one_at_a_time_worlds: list[str] = field(
        default_factory=lambda: [
            "default",
            "code_speed_rule",
            "no_yield",
            "struck_stay",
            "box_collisions",
            "gap_rule",
            "code_collision_penalty",
            "charge_vetoed",
            "code_updates",
            "staged_epsilon",
            "keras_network",
        ]
    )
    # The bfloat16 speed mode against float32: these worlds' runs in these experiments (or
    # claims_experiments), each paired by seed with the default world's (float32) runs.
    precision_experiments: list[str] = field(default_factory=lambda: ["precision"])
    precision_worlds: list[str] = field(default_factory=lambda: ["bfloat16"])
    calibration_experiment: str = "calibration"
    # Transfer between simulators: '<training world>:<test core>' pairs, found in these
    # experiments (each paired with the same train run's test in its own traffic, there or in
    # claims_experiments).
    transfer_experiments: list[str] = field(default_factory=lambda: ["transfer"])
    transfer_directions: list[str] = field(default_factory=lambda: ["default:sumo", "sumo:fast"])
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    gif: GifConfig = field(default_factory=GifConfig)
    log_to_mlflow: bool = True
    report_mlflow_experiment: str = "lcbench"
    progress: bool = True


def check_report_config(cfg: ReportConfig) -> None:
    """Refuse values a type cannot rule out, one line naming the key (before MLflow is read)."""

    def need(ok: bool, key: str, value, why: str) -> None:
        if not ok:
            raise ConfigError(f"{key}={value!r}: {why}")

    boot, gif = cfg.bootstrap, cfg.gif
    need(0 < boot.confidence < 1, "bootstrap.confidence", boot.confidence, "must be in (0, 1)")
    need(boot.n_resamples >= 1, "bootstrap.n_resamples", boot.n_resamples, "must be >= 1")
    need(gif.method in METHODS, "gif.method", gif.method, f"expected one of {METHODS}")
    need(
        cfg.train_episodes_in_figure >= 1,
        "train_episodes_in_figure",
        cfg.train_episodes_in_figure,
        "must be >= 1",
    )
    names = {
        "experiment_name": [cfg.experiment_name] if cfg.experiment_name else [],
        "mlflow_experiments": cfg.mlflow_experiments or [],
        "paper_experiment": [cfg.paper_experiment],
        "ablation_experiment": [cfg.ablation_experiment],
        "ablation_fill_from": cfg.ablation_fill_from,
        "report_mlflow_experiment": [cfg.report_mlflow_experiment],
        "claims_experiments": cfg.claims_experiments,
        "claims_worlds": cfg.claims_worlds,
        "one_at_a_time_worlds": cfg.one_at_a_time_worlds,
        "precision_experiments": cfg.precision_experiments,
        "precision_worlds": cfg.precision_worlds,
        "calibration_experiment": [cfg.calibration_experiment],
        "transfer_experiments": cfg.transfer_experiments,
    }
    for key, values in names.items():  # they name MLflow experiments, runs and folders
        for value in values:
            check_name(key, value)
    for direction in cfg.transfer_directions:
        Direction.parse(direction)
    check_out_dir(cfg.out_dir)


PREVIOUS_REPORT = ("index.html", "paper_table.md")  # a folder holding these is a report's


def _inside(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def check_out_dir(out_dir: str) -> None:
    """Refuse an out_dir that is a file, or a folder outside the project that holds something
    other than an earlier report (the report writes and overwrites files in it)."""
    out = Path(out_dir).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out_dir={out_dir!r}: is a file, not a folder")
    if _inside(out, REPO_ROOT.resolve()) or not out.exists():
        return
    if any(out.iterdir()) and not any((out / name).is_file() for name in PREVIOUS_REPORT):
        raise ConfigError(
            f"out_dir={out_dir!r}: a folder outside the project that is neither empty nor an"
            " earlier report; the report would write into it: choose an empty folder"
        )


@dataclass
class ReportResult:
    """Everything the stage wrote and computed, for callers and tests."""

    out_dir: Path
    files: dict[str, Path]
    paper: pd.DataFrame
    ablation: pd.DataFrame
    comparison: Comparison
    compute: pd.DataFrame
    gif_note: str
    report_run_id: str | None
    data: RunData
    matrix: pd.DataFrame
    worlds: pd.DataFrame
    calibration: pd.DataFrame
    precision: pd.DataFrame | None = None  # per precision world and method (claims.world_table)
    transfer: pd.DataFrame | None = None  # per direction and method (report.transfer)
    robust: pd.DataFrame | None = None  # IQM per method and metric (tables.robust_table)
    improvement: pd.DataFrame | None = None  # P(rule-based DQN better than DQN) per metric


FILES = {
    "paper_md": "paper_table.md",
    "paper_csv": "paper_table.csv",
    "paper_tex": "paper_table.tex",
    "paper_seeds_csv": "paper_table_per_seed.csv",
    "improvement_csv": "paper_improvement.csv",
    "ablation_md": "ablation_table.md",
    "ablation_csv": "ablation_table.csv",
    "compute_md": "compute.md",
    "claims_md": "claims_matrix.md",
    "claims_csv": "claims_matrix.csv",
    "worlds_md": "one_at_a_time.md",
    "worlds_csv": "one_at_a_time.csv",
    "precision_md": "precision.md",
    "precision_csv": "precision.csv",
    "calibration_md": "calibration.md",
    "calibration_csv": "calibration.csv",
    "transfer_md": "transfer.md",
    "transfer_csv": "transfer.csv",
    "claims_png": "figures/claims_matrix.png",
    "worlds_png": "figures/one_at_a_time.png",
    "precision_png": "figures/precision.png",
    "calibration_png": "figures/calibration.png",
    "transfer_png": "figures/transfer.png",
    "lane_changes_png": "figures/lane_changes_train_test.png",
    "training_png": "figures/training_curves.png",
    "ablation_png": "figures/reward_ablation.png",
    "gif": "figures/test_lap.gif",
    "html": "index.html",
}


def _stats(data: RunData, **select) -> pd.DataFrame:
    return per_run_stats(data, data.select("test", world="default", **select))


def ablation_stats(data: RunData, cfg: ReportConfig) -> pd.DataFrame:
    """Test runs of the ablation sweep, completed from `ablation_fill_from` experiments.

    A sweep skips a run whose config hash is already FINISHED (experiment_name is not hashed),
    so the ablation's `paper` variant usually lives in the paper_table sweep under that tag.
    Such runs fill only combinations the ablation lacks, and only its seeds when it has any.
    """
    methods, world = cfg.ablation_methods, "default"
    own = data.select("test", experiment=cfg.ablation_experiment, method=methods, world=world)
    fill_from = [e for e in cfg.ablation_fill_from if e != cfg.ablation_experiment]
    fill = data.select("test", experiment=fill_from or None, method=methods, world=world)
    if not fill_from or fill.empty:
        return per_run_stats(data, own)
    have = set(zip(own["reward"], own["rules"], own["method"], strict=True))
    seeds = set(own["seed"].dropna())
    keep = [
        (r, f, m) not in have and (not seeds or s in seeds)
        for r, f, m, s in zip(
            fill["reward"], fill["rules"], fill["method"], fill["seed"], strict=True
        )
    ]
    fill = (
        fill[keep]
        .sort_values("start_time")
        .drop_duplicates(["reward", "rules", "method", "seed"], keep="last")
    )
    return per_run_stats(data, pd.concat([own, fill], ignore_index=True))


ROBUST_INTRO = (
    "The RL evaluation literature's statistics (Agarwal et al., NeurIPS 2021): per method the "
    "interquartile mean (IQM: the mean of the middle 50%) over seeds of the same per-seed "
    "numbers, then two {pct} stratified bootstrap intervals ({n} resamples, scipy): the first "
    "resamples the seeds, the second each seed's test episodes within that seed (the seeds are "
    "the strata). Last line: the probability of improvement, P(a seed of rule-based DQN does "
    "better than a seed of DQN) over every pair of seeds, ties counting half, better meaning "
    "faster, safer, fewer lane changes and fewer collisions; its interval resamples each "
    "method's seeds on their own."
)


def _robust_markdown(cfg: ReportConfig, robust, poi) -> list[str]:
    header, rows = robust_display(robust, poi)
    pct = f"{cfg.bootstrap.confidence:.0%}"
    intro = ROBUST_INTRO.format(pct=pct, n=cfg.bootstrap.n_resamples)
    return ["## IQM and probability of improvement", "", intro, "", to_markdown(header, rows)]


def _paper_markdown(cfg: ReportConfig, table, comparison, stats, robust, poi) -> str:
    header, rows = paper_display(table)
    pct = f"{cfg.bootstrap.confidence:.0%}"
    lines = [
        "# Paper table: test metrics per method",
        "",
        f"Source: FINISHED test runs tagged `lcbench.experiment={cfg.paper_experiment}`, "
        f"`lcbench.reward={cfg.paper_reward}`. Each cell: mean over seeds [{pct} percentile "
        f"bootstrap interval over seeds, {cfg.bootstrap.n_resamples} resamples]. "
        "Per seed: average speed and lane changes are means over its test episodes, safety rate "
        "is the share of test episodes without a collision, collisions per 100 km are its test "
        "collisions over its test distance. 'Paper' columns: the report's table (one seed; "
        "docs/paper.md).",
        "",
        to_markdown(header, rows),
        comparison.line,
        "",
        *_robust_markdown(cfg, robust, poi),
    ]
    if stats.empty:
        lines.append("No FINISHED test runs found for this experiment; nothing is estimated.")
    return "\n".join(lines) + "\n"


def _ablation_markdown(cfg: ReportConfig, table) -> str:
    header, rows = ablation_display(table)
    pct = f"{cfg.bootstrap.confidence:.0%}"
    any_rows = bool((table["n_seeds"].fillna(0) > 0).any()) if len(table) else False
    lines = [
        "# Reward ablation: every reward variant with the rule filter on and off",
        "",
        f"Source: FINISHED test runs tagged `lcbench.experiment={cfg.ablation_experiment}`, "
        f"methods {', '.join(cfg.ablation_methods)}. Each cell: mean over seeds [{pct} bootstrap "
        "interval over seeds]; chain collisions are traffic collisions set off behind the ego "
        "after its lane change, per test episode. Combinations the sweep skipped because the "
        f"same config had FINISHED in {', '.join(cfg.ablation_fill_from) or 'another sweep'} "
        "are taken from there (column Source), restricted to the ablation's seeds.",
        "",
        to_markdown(header, rows),
    ]
    if not any_rows:
        lines.append(
            f"No FINISHED `{cfg.ablation_experiment}` test runs in MLflow yet: "
            "every row is 'no runs'."
        )
    return "\n".join(lines) + "\n"


CLAIMS_INTRO = (
    "Rows: worlds (conf/world/), columns: the paper's claims. Each cell: the verdict, the "
    "difference paired by seed (a seed's methods meet the same test laps) and its {pct} "
    "bootstrap interval over seeds, and n. C1-C4: rule-based DQN minus DQN (C4: minus rules "
    "only) on the test laps; C5: rule-based DQN's test lane changes minus those of its first "
    "{early} training episodes. A claim holds when the interval lies on its side of 0, is "
    "reversed when it lies on the other, and is not resolved otherwise (or with one seed); C2 is "
    "a non-inferiority claim with a margin of {margin} MPH. With {range_only} seeds or fewer "
    "the {pct} interval is the range of the seeds' differences (a resample draws only the "
    "smallest with a chance above its tail), so a verdict there says that every seed agrees, "
    "not more. P(improvement) (Agarwal et al., "
    "NeurIPS 2021): the probability that a seed of the claim's side does better than a seed of "
    "the other in the claim's direction, over every pair of the same seeds, ties counting half "
    "(C2's margin plays no part), [{pct} stratified bootstrap interval, each side's seeds "
    "resampled on their own]."
)


def _claims_intro(cfg: ReportConfig) -> str:
    return CLAIMS_INTRO.format(
        pct=f"{cfg.bootstrap.confidence:.0%}",
        early=cfg.train_episodes_in_figure,
        margin=next(c for c in CLAIMS if c.key == "C2").margin,
        range_only=range_only_sizes(cfg.bootstrap.confidence),
    )


def _claims_markdown(cfg: ReportConfig, matrix: pd.DataFrame) -> str:
    header, rows = claims_display(matrix, cfg.claims_worlds)
    intro = _claims_intro(cfg)
    lines = ["# Claims matrix: which of the paper's claims hold in which world", "", intro, ""]
    where = ", ".join(cfg.claims_experiments)
    lines.append(f"Source: FINISHED test runs tagged with each world, in {where}.")
    lines += ["", to_markdown(header, rows)]
    return "\n".join(lines) + "\n"


def _worlds_markdown(cfg: ReportConfig, table: pd.DataFrame) -> str:
    header, rows = world_display(table)
    pct = f"{cfg.bootstrap.confidence:.0%}"
    lines = [
        "# One assumption at a time: each option of the published code alone",
        "",
        f"From the default world, each world switches one option on. Cell: mean over seeds [{pct} "
        "bootstrap interval]; Δ: the difference to the same method in the default world, paired "
        f"by seed [{pct} interval]. Source: FINISHED test runs in "
        f"{', '.join(cfg.claims_experiments)}. Where a world's options act only through the "
        "rule filter and a method runs without it, its runs are the default world's: they "
        "would be bit for bit the same and hash the same, so the sweep does not compute them "
        "again.",
        "",
        to_markdown(header, rows),
    ]
    return "\n".join(lines) + "\n"


PRECISION_INTRO = (
    "`agent.precision=bfloat16` runs the network's matrix products in bfloat16 (parameters, "
    "Adam, the loss and the test stage stay float32), an optional speed mode that the reference "
    "runs never use. Rows: DQN and rule-based DQN trained in bfloat16 and tested as usual. Cell: "
    "mean over seeds [{pct} bootstrap interval]; Δ: bfloat16 minus the same method and seed "
    "in float32 (the default world's runs), [{pct} interval]. An interval that holds 0 means "
    "these seeds cannot tell the two precisions apart."
)


def _no_precision_runs(cfg: ReportConfig, table: pd.DataFrame) -> str | None:
    """The line saying the precision worlds have no runs yet, or None when they have some."""
    precise = table[table["world"].isin(cfg.precision_worlds)] if len(table) else table
    if len(precise) and (precise["n_seeds"] > 0).any():
        return None
    worlds, runs = ", ".join(cfg.precision_worlds), ", ".join(cfg.precision_experiments)
    return f"No FINISHED {worlds} test runs in {runs} yet: their rows are 'no runs'."


def _precision_markdown(cfg: ReportConfig, table: pd.DataFrame) -> str:
    header, rows = world_display(table)
    where = ", ".join(cfg.precision_experiments + cfg.claims_experiments)
    lines = ["# Precision: does bfloat16 learn as well as float32?", ""]
    lines += [PRECISION_INTRO.format(pct=f"{cfg.bootstrap.confidence:.0%}"), ""]
    lines += [f"Source: FINISHED test runs in {where}.", "", to_markdown(header, rows)]
    missing = _no_precision_runs(cfg, table)
    if missing:
        lines.append(missing)
    return "\n".join(lines) + "\n"


TRANSFER_INTRO = (
    "Policies trained in one traffic model and tested (greedy, the same test-lap seeds) in the "
    "other: rows give the simulator a policy trained in and the one it is tested in. Each cell: "
    "the mean over seeds [{pct} bootstrap interval over seeds] in the traffic it trained in → in "
    "the other traffic; Δ: other minus own, paired by seed (the same train run tested in both), "
    "[{pct} interval]. Only seeds tested in both count."
)


def _transfer_markdown(cfg: ReportConfig, table: pd.DataFrame) -> str:
    header, rows = transfer_display(table)
    intro = TRANSFER_INTRO.format(pct=f"{cfg.bootstrap.confidence:.0%}")
    lines = ["# Transfer between simulators", "", intro, ""]
    where = ", ".join(cfg.transfer_experiments)
    lines.append(
        f"Source: FINISHED transfer test runs (tag `lcbench.test_core`) in {where}, and the "
        f"tests of the same train runs in their own traffic in {where} or "
        f"{', '.join(cfg.claims_experiments)}."
    )
    lines += ["", to_markdown(header, rows)]
    if not len(table) or not (table["n_seeds"] > 0).any():
        lines.append(f"No FINISHED transfer test runs in {where} yet: every row is 'no runs'.")
    return "\n".join(lines) + "\n"


def _calibration_markdown(cfg: ReportConfig, table: pd.DataFrame) -> str:
    header, rows = calibration_display(table)
    lines = [
        "# Calibration: the baselines in each traffic setting",
        "",
        f"Source: FINISHED test runs of experiment `{cfg.calibration_experiment}` (no learning). "
        "Cars in grid: traffic cars within the ego's 45-row grid (60 m ahead, 30 m behind) per "
        "decision, the mean over the laps. Per baseline: test speed (MPH) / lane changes per lap "
        "/ collisions per 100 km.",
        "",
        to_markdown(header, rows),
    ]
    if table.empty:
        lines.append(f"No FINISHED `{cfg.calibration_experiment}` test runs in MLflow yet.")
    return "\n".join(lines) + "\n"


def _gif(cfg: ReportConfig, data: RunData, path: Path) -> tuple[Path | None, str]:
    """The test-lap clip from MLflow; returns (path or None, a sentence for the page)."""
    if not cfg.gif.enabled:
        return None, "Test-lap clip disabled in the report config (gif.enabled=false)."
    clip = fetch_clip(data, cfg.gif.method, cfg.paper_experiment, path)
    return clip.path, clip.description


def _html(
    cfg, data, files, paper_tbl, comparison, ablation_tbl, gif_path, gif_note, pstats, ctable, extra
) -> str:
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    n_train = int((data.runs["stage"] == "train").sum()) if len(data.runs) else 0
    n_test = int((data.runs["stage"] == "test").sum()) if len(data.runs) else 0
    meta = [
        f"Generated {now} from MLflow at {describe_store(data.tracking_uri)} "
        f"({n_train} training and {n_test} test runs FINISHED).",
        "Every number below is read back from MLflow; nothing is typed in except the paper's "
        "values, which are marked as such.",
    ]
    pct = f"{cfg.bootstrap.confidence:.0%}"
    sections = []
    s = Section("Paper table")
    s.text(
        f"Test metrics per method, experiment '{cfg.paper_experiment}', reward "
        f"'{cfg.paper_reward}'. Cell: mean over seeds [{pct} bootstrap interval over seeds]. "
        "Shaded columns: the paper's values (one seed, Udacity simulator)."
    )
    header, rows = paper_display(paper_tbl)
    s.table(header, rows, paper_cols={i for i, h in enumerate(header) if h == "Paper"})
    s.text(comparison.line, "verdict")
    s.text(ROBUST_INTRO.format(pct=pct, n=cfg.bootstrap.n_resamples))
    header, rows = robust_display(extra["robust"], extra["improvement"])
    s.table(header, rows)
    for note in data.notes:
        s.text(note, "note")
    sections.append(s)
    s = Section("Frequency of lane changes")
    s.text(
        "Lane changes per episode in the first training episodes and in the test episodes, "
        "as in the report's figure."
    )
    s.text(
        figures.lane_change_means(
            data,
            experiment=cfg.paper_experiment,
            reward=cfg.paper_reward,
            n_train=cfg.train_episodes_in_figure,
            methods=cfg.methods,
        )
    )
    s.image(files["lane_changes_png"], "Lane changes per episode, training vs test")
    sections.append(s)
    s = Section("Training curves")
    s.image(files["training_png"], "Lane changes, speed, collisions and return per episode")
    sections.append(s)
    s = Section("Reward ablation")
    header, rows = ablation_display(ablation_tbl)
    s.text(
        f"Experiment '{cfg.ablation_experiment}': every reward variant with the rule filter "
        f"on and off. Cell: mean over seeds [{pct} bootstrap interval]."
    )
    s.table(header, rows, text_cols=(0, 1, 2, 3))
    if not (ablation_tbl["n_seeds"].fillna(0) > 0).any():
        s.text(f"No FINISHED '{cfg.ablation_experiment}' test runs in MLflow yet.", "warn")
    s.image(files["ablation_png"], "Reward ablation, filter on vs off")
    sections.append(s)
    s = Section("Claims matrix")
    s.text(_claims_intro(cfg))
    header, rows = claims_display(extra["matrix"], cfg.claims_worlds)
    s.table(header, rows, text_cols=tuple(range(len(header))))
    s.image(files["claims_png"], "Claims matrix: verdict and paired difference per world")
    sections.append(s)
    s = Section("One assumption at a time")
    s.text(
        "From the default world, each world switches one option of the published code on; Δ is "
        f"the difference to the default world, paired by seed [{pct} bootstrap interval]."
    )
    header, rows = world_display(extra["worlds"])
    s.table(header, rows, text_cols=(0, 1))
    s.image(files["worlds_png"], "Each option alone: difference to the default world")
    sections.append(s)
    s = Section("Precision: bfloat16 against float32")
    s.text(PRECISION_INTRO.format(pct=pct))
    header, rows = world_display(extra["precision"])
    s.table(header, rows, text_cols=(0, 1))
    missing = _no_precision_runs(cfg, extra["precision"])
    if missing:
        s.text(missing, "warn")
    s.image(files["precision_png"], "bfloat16 minus float32, paired by seed")
    sections.append(s)
    s = Section("Transfer between simulators")
    s.text(TRANSFER_INTRO.format(pct=pct))
    header, rows = transfer_display(extra["transfer"])
    s.table(header, rows, text_cols=tuple(range(len(header))))
    if not len(extra["transfer"]) or not (extra["transfer"]["n_seeds"] > 0).any():
        where = ", ".join(cfg.transfer_experiments)
        s.text(f"No FINISHED transfer test runs in {where} yet.", "warn")
    s.image(files["transfer_png"], "Test metrics in the training traffic and in the other")
    sections.append(s)
    s = Section("Calibration")
    s.text(
        f"Experiment '{cfg.calibration_experiment}': the baselines (no learning) in each traffic "
        "setting; cars in grid per decision, and per baseline MPH / lane changes / collisions "
        "per 100 km."
    )
    header, rows = calibration_display(extra["calibration"])
    s.table(header, rows, text_cols=(1, 2))
    if extra["calibration"].empty:
        s.text(f"No FINISHED '{cfg.calibration_experiment}' test runs in MLflow yet.", "warn")
    s.image(files["calibration_png"], "Calibration: baseline speed against traffic density")
    sections.append(s)
    s = Section("A test lap")
    cls = "warn" if gif_path is None else "note"
    s.text(gif_note, cls)
    if gif_path is not None:
        s.image(gif_path, "Test lap rendered by highway-env; the view follows the ego")
    sections.append(s)
    s = Section("Compute")
    s.text(COMPUTE_INTRO)
    header, rows = compute_display(ctable)
    s.table(header, rows, text_cols=(0, 1, 2))
    sections.append(s)
    s = Section("Per-seed test results")
    s.raw("<details><summary>One row per FINISHED test run behind the paper table</summary>")
    header, rows = per_seed_display(pstats)
    s.table(header, rows, text_cols=(0, 1))
    s.raw("</details>")
    sections.append(s)
    s = Section("Package versions")
    s.text(
        "What the runs above recorded of their packages when they ran (tags "
        "lcbench.version.<package>); a package with two versions was not the same in every run."
        " The CPU rows say on which kind of CPU they computed (tag lcbench.cpu): the learner's"
        " float rounding differs between kinds, so a run is bitwise reproducible on its own kind."
    )
    s.table(["Package", "Version", "Runs"], package_versions(data.runs), text_cols=(0, 1))
    sections.append(s)
    s = Section("Files")
    where = " and logged to the MLflow report run" if cfg.log_to_mlflow else ""
    written = [FILES[k] for k, p in files.items() if k != "html" and p is not None]
    s.text(f"Also written next to this page{where}: " + ", ".join(written) + ".")
    sections.append(s)
    return render_page("lcbench: lane-change DQN with rule-based constraints", meta, sections)


def _log_report_run(cfg: ReportConfig, uri: str, out_dir: Path, files: dict[str, Path]) -> str:
    client = MlflowClient(tracking_uri=uri)
    exp_id = tracking.ensure_experiment(client, cfg.report_mlflow_experiment, uri)
    tags = {
        TAGS["stage"]: REPORT_STAGE,
        TAGS["experiment"]: cfg.paper_experiment,
        ABLATION_EXPERIMENT_TAG: cfg.ablation_experiment,
    }
    run = retry(client.create_run, exp_id, tags=tags, run_name=f"report-{cfg.paper_experiment}")
    rid = run.info.run_id
    try:
        flat = {k: str(v)[:500] for k, v in asdict(cfg).items() if k not in ("bootstrap", "gif")}
        flat.update({f"bootstrap.{k}": str(v) for k, v in asdict(cfg.bootstrap).items()})
        for k, v in flat.items():
            retry(client.log_param, rid, k, v)
        for path in files.values():
            if path is not None and Path(path).exists():
                rel = Path(path).relative_to(out_dir).parent
                retry(client.log_artifact, rid, str(path), None if str(rel) == "." else str(rel))
        retry(client.set_terminated, rid, "FINISHED")
    except BaseException:
        retry(client.set_terminated, rid, "FAILED")
        raise
    return rid


def build_report(cfg: ReportConfig) -> ReportResult:
    """Read MLflow, write every report file under cfg.out_dir, log them to a report run. A
    report that fails leaves no folder it made behind empty."""
    check_out_dir(cfg.out_dir)
    out = Path(cfg.out_dir)
    if not _inside(out.expanduser().resolve(), REPO_ROOT.resolve()):
        log.warning("writing the report outside the project, into %s", out.resolve())
    made = [d for d in (out, out / "figures") if not d.exists()]
    (out / "figures").mkdir(parents=True, exist_ok=True)
    try:
        return _build_report(cfg, out)
    except BaseException:
        for folder in reversed(made):
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        raise


def _build_report(cfg: ReportConfig, out: Path) -> ReportResult:
    if cfg.experiment_name:
        name = cfg.experiment_name
        cfg = replace(cfg, paper_experiment=name, ablation_experiment=name)
    files = {k: out / v for k, v in FILES.items()}
    data = load_runs(
        cfg.tracking_uri, mlflow_experiments=cfg.mlflow_experiments, progress=cfg.progress
    )
    boot = cfg.bootstrap

    pstats = _stats(data, experiment=cfg.paper_experiment, reward=cfg.paper_reward)
    ptable = paper_table(pstats, boot, methods=cfg.methods)
    robust = robust_table(data, pstats, boot, methods=cfg.methods)
    poi = improvement(pstats, boot)
    ptable = ptable.merge(robust.drop(columns=["label", "n_seeds"]), on="method", how="left")
    comparison = compare_rule_dqn(pstats, boot)
    for rec in pstats[pstats["summary_mismatch"].astype(bool)].to_dict("records"):
        data.notes.append(
            f"Test run {rec['run_id']} ({rec['method']}, seed {rec['seed']}): its logged "
            f"summaries disagree with its episodes ({rec['summary_mismatch']}); the table uses "
            "the episodes."
        )
    files["paper_md"].write_text(_paper_markdown(cfg, ptable, comparison, pstats, robust, poi))
    ptable.to_csv(files["paper_csv"], index=False)
    poi.to_csv(files["improvement_csv"], index=False)
    with_source_ids(pstats.sort_values(["method", "seed"])).to_csv(
        files["paper_seeds_csv"], index=False
    )
    header, rows = paper_display(ptable)
    files["paper_tex"].write_text(
        to_latex(
            header,
            rows,
            caption=f"Test metrics per method: mean over seeds [{boot.confidence:.0%} bootstrap "
            "interval]; Paper = the report's values. " + comparison.line,
            label="tab:paper",
        )
    )

    astats = ablation_stats(data, cfg)
    atable = ablation_table(astats, boot, rewards=cfg.rewards)
    files["ablation_md"].write_text(_ablation_markdown(cfg, atable))
    atable.to_csv(files["ablation_csv"], index=False)
    ctable = compute_table(data.runs)
    files["compute_md"].write_text(compute_markdown(ctable))

    matrix = claims_matrix(
        data, cfg.claims_worlds, cfg.claims_experiments, boot, cfg.train_episodes_in_figure
    )
    files["claims_md"].write_text(_claims_markdown(cfg, matrix))
    matrix.to_csv(files["claims_csv"], index=False)
    figures.claims_matrix(matrix, files["claims_png"], cfg.claims_worlds, CLAIMS)
    worlds = world_table(data, cfg.one_at_a_time_worlds, cfg.claims_experiments, boot)
    files["worlds_md"].write_text(_worlds_markdown(cfg, worlds))
    worlds.to_csv(files["worlds_csv"], index=False)
    figures.world_deltas(worlds, files["worlds_png"], ABLATION_METRICS, confidence=boot.confidence)
    precision = world_table(
        data,
        ["default", *cfg.precision_worlds],
        cfg.precision_experiments + cfg.claims_experiments,
        boot,
    )
    files["precision_md"].write_text(_precision_markdown(cfg, precision))
    precision.to_csv(files["precision_csv"], index=False)
    figures.world_deltas(
        precision,
        files["precision_png"],
        ABLATION_METRICS,
        title=", ".join(cfg.precision_worlds),
        confidence=boot.confidence,
    )
    calibration = calibration_table(data, cfg.calibration_experiment)
    files["calibration_md"].write_text(_calibration_markdown(cfg, calibration))
    calibration.to_csv(files["calibration_csv"], index=False)
    figures.calibration(calibration, files["calibration_png"])
    directions = [Direction.parse(d) for d in cfg.transfer_directions]
    transfer = transfer_table(
        data, directions, cfg.claims_experiments, cfg.transfer_experiments, boot
    )
    files["transfer_md"].write_text(_transfer_markdown(cfg, transfer))
    transfer.to_csv(files["transfer_csv"], index=False)
    figures.transfer(
        transfer, files["transfer_png"], METRICS, direction_label, confidence=boot.confidence
    )
    extra = {"matrix": matrix, "worlds": worlds, "calibration": calibration}
    extra["precision"] = precision
    extra["transfer"] = transfer
    extra |= {"robust": robust, "improvement": poi}

    figures.lane_changes_train_test(
        data,
        files["lane_changes_png"],
        experiment=cfg.paper_experiment,
        reward=cfg.paper_reward,
        n_train=cfg.train_episodes_in_figure,
        methods=cfg.methods,
    )
    figures.training_curves(
        data,
        files["training_png"],
        experiment=cfg.paper_experiment,
        reward=cfg.paper_reward,
        methods=cfg.methods,
    )
    figures.reward_ablation(
        atable,
        files["ablation_png"],
        ABLATION_METRICS,
        rewards=cfg.rewards,
        confidence=boot.confidence,
    )

    if files["gif"].exists():
        files["gif"].unlink()
    gif_path, gif_note = _gif(cfg, data, files["gif"])
    if gif_path is None:
        files["gif"] = None
    files["html"].write_text(
        _html(
            cfg, data, files, ptable, comparison, atable, gif_path, gif_note, pstats, ctable, extra
        )
    )
    rid = _log_report_run(cfg, data.tracking_uri, out, files) if cfg.log_to_mlflow else None
    log.info("report written to %s%s", out, f" and logged to run {rid}" if rid else "")
    return ReportResult(
        out, files, ptable, atable, comparison, ctable, gif_note, rid, data, **extra
    )


__all__ = [
    "ReportConfig",
    "GifConfig",
    "ReportResult",
    "build_report",
    "check_report_config",
    "METRICS",
]
