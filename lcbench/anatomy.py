"""Collision anatomy: what each of the ego's collisions in a test lap was, from a replay.

A test run logs how many collisions each lap had, not what they were, and "DQN is unsafe
because its traffic does not yield" is a claim about what they were. A test lap is a pure
function of its config, its seed and a fixed policy, so a FINISHED test run's colliding laps can
be driven again exactly: `replay_run` does that for the laps whose logged collisions are
non-zero, checks that each replayed lap logs what the run logged (else the run is reported as
not replayed, never classified), and classifies each of the ego's collisions by the state one
simulation step before it (`classify`): the traffic car nearest the ego then is the one it
touches next; whether that car was behind the ego, beside it or ahead, which of the two was
changing lanes, and whether it was standing.
"""

from __future__ import annotations

import ast
import csv
import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from lcbench.agents.evaluate import run_episodes
from lcbench.config import check_name
from lcbench.env import EnvConfig
from lcbench.env.fast_traffic import BOX_M
from lcbench.env.traffic import TrafficSnapshot, lane_band
from lcbench.errors import ConfigError, first_line
from lcbench.names import METHOD_LABELS, METHODS
from lcbench.report.data import REPO_ROOT

log = logging.getLogger(__name__)

# Each kind: (name, what it says). The order is the tables' and the figure's. Who was changing
# lanes comes first: a car that moves into another's lane is the cause whatever the positions.
KINDS = {
    "rear_in_lane": "struck from behind, both in lane: a follower that did not brake",
    "other_cut_in": "a traffic car changing lanes into the ego",
    "ego_cut_in": "the ego changing lanes into a car beside or behind it",
    "ahead_changing": "the ego changing lanes into a car ahead",
    "both_changing": "both changing lanes at once",
    "ahead_stopped": "into a standing car ahead (a wreck or a stopped car), both in lane",
    "ahead_in_lane": "into a moving car ahead, both in lane",
    "side_in_lane": "side by side, both in lane",
    "none_near": "no traffic car within two lanes one step before",
}
CHANGING_M = 0.5
"""A car is changing lanes while its centre is further than this from its target lane's centre
(the ego) or from its lane's centre (a traffic car, whose target the snapshot does not hold)."""
STANDING_MPS = 1.0
SIDE_M = 2.5
"""Half a car's length: centres closer than this along the road are side by side."""


@dataclass(frozen=True)
class EgoState:
    x: float
    y: float
    speed: float
    target_lane: int
    reach: tuple[float, float]  # centre-to-centre distances of a contact: along, across


@dataclass(frozen=True)
class Contact:
    """One of the ego's collisions, classified."""

    kind: str
    dx: float  # the other car's centre minus the ego's, along the road, one step before
    dy: float  # and across it
    closing_mps: float  # the speed of the car behind minus that of the car ahead
    other_speed_mps: float


def classify(
    ego: EgoState, scene: TrafficSnapshot, lane_width: float, lanes_count: int, count: int = 1
) -> list[Contact]:
    """The ego's `count` collisions of a step, from the state one step before it: the `count`
    traffic cars nearest the ego in units of its reach (a contact at 1 in either direction)
    are the ones it touched."""
    if len(scene.x) == 0:
        return [Contact("none_near", math.nan, math.nan, math.nan, math.nan)] * count
    dx = scene.x - ego.x
    dy = scene.y - ego.y
    along, across = ego.reach
    nearest = np.argsort(np.maximum(abs(dx) / along, abs(dy) / across), kind="stable")[:count]
    ego_changing = (
        lane_band(ego.y, lane_width, lanes_count) != ego.target_lane
        or abs(ego.y - ego.target_lane * lane_width) > CHANGING_M
    )
    contacts = [
        _contact(
            float(dx[i]),
            float(dy[i]),
            float(scene.speed[i]),
            abs(float(scene.y[i]) - int(scene.lane[i]) * lane_width) > CHANGING_M,
            ego,
            ego_changing,
            lane_width,
        )
        for i in nearest
    ]
    missing = count - len(contacts)
    return contacts + [Contact("none_near", math.nan, math.nan, math.nan, math.nan)] * missing


def _contact(
    dx: float,
    dy: float,
    speed: float,
    other_changing: bool,
    ego: EgoState,
    ego_changing: bool,
    lane_width: float,
) -> Contact:
    closing = speed - ego.speed if dx < 0 else ego.speed - speed
    if abs(dy) >= 2 * lane_width:
        kind = "none_near"
    elif ego_changing and other_changing:
        kind = "both_changing"
    elif other_changing:
        kind = "other_cut_in"
    elif ego_changing:
        kind = "ahead_changing" if dx >= SIDE_M else "ego_cut_in"
    elif abs(dx) < SIDE_M:
        kind = "side_in_lane"
    elif dx < 0:
        kind = "rear_in_lane"
    else:
        kind = "ahead_stopped" if speed < STANDING_MPS else "ahead_in_lane"
    return Contact(kind, dx, dy, closing, speed)


class CollisionWatch:
    """Classifies the ego's collisions as an env drives: it wraps the env's traffic core's
    `step` (again after every reset, which may build a new core), noting the ego's and the
    traffic's state before each simulation step and classifying the step's collisions."""

    def __init__(self, env) -> None:
        self.env = env.unwrapped
        self.contacts: list[Contact] = []

    def attach(self) -> None:
        """After a reset: watch the lap's traffic core."""
        traffic = self.env.traffic
        if getattr(traffic, "_collision_watch", None) is self:
            return
        step = traffic.step
        box = self.env.params.collision_shape == "box"
        ego = self.env.vehicle
        reach = BOX_M if box else (float(ego.LENGTH), float(ego.WIDTH))

        def watched(dt):
            ego = self.env.vehicle
            before = EgoState(
                float(ego.position[0]),
                float(ego.position[1]),
                float(ego.speed),
                int(ego.target_lane_index[2]),
                reach,
            )
            scene = traffic.snapshot()
            events = step(dt)
            if events.ego_collisions:
                p = self.env.params
                self.contacts += classify(
                    before, scene, p.lane_width, p.lanes_count, events.ego_collisions
                )
            return events

        traffic.step = watched
        traffic._collision_watch = self


@dataclass
class Replay:
    """A test run's colliding laps, replayed: per lap its record and its contacts."""

    episodes: list[int]
    records: list[dict]
    contacts: list[list[Contact]]
    mismatch: str | None = None  # a replayed lap that logged other values than the run's


REPLAY_CHECKED = ("collisions", "lane_changes", "avg_speed_mph", "distance_m")


def replay_run(
    env_cfg: EnvConfig,
    make_policy: Callable[[object], Callable[[dict], int]],
    seed: int,
    logged: dict[int, dict[str, float]],
) -> Replay:
    """Drive again the test laps of `logged` ({episode: its logged metrics}) with a non-zero
    collision count, classifying each collision; `mismatch` names the first lap whose replay
    logs another value than the run did (the run then says nothing about its collisions)."""
    episodes = sorted(e for e, values in logged.items() if values.get("collisions", 0) > 0)
    watch: CollisionWatch | None = None
    per_lap: list[list[Contact]] = []

    def on_reset(env) -> None:  # a new lap: its own list of contacts
        nonlocal watch
        watch = watch or CollisionWatch(env)
        watch.contacts = []
        per_lap.append(watch.contacts)
        watch.attach()

    records = run_episodes(env_cfg, make_policy, seed, episodes, progress=False, on_reset=on_reset)
    mismatch = None
    for record in records:
        want = logged[record["episode"]]
        bad = [k for k in REPLAY_CHECKED if k in want and float(record[k]) != float(want[k])]
        if bad:
            mismatch = (
                f"test lap {record['episode']}: replayed {bad[0]}={record[bad[0]]!r}, "
                f"logged {want[bad[0]]!r}"
            )
            break
    return Replay(episodes, records, per_lap, mismatch)


def env_config_of(options: dict[str, str], test_core: str | None = None) -> EnvConfig:
    """The env a test run drove, from its params (`env.*` keys, as MLflow holds them: Python
    reprs; a key the run lacks is today's default) and its transfer core, if any."""
    values: dict = {}
    for key, text in options.items():
        if not key.startswith("env."):
            continue
        parts = key.split(".")[1:]
        where = values
        for part in parts[:-1]:
            where = where.setdefault(part, {})
        where[parts[-1]] = _value(text)
    cfg = EnvConfig.from_dict(values)
    return cfg if test_core is None else dataclasses.replace(cfg, traffic_core=test_core)


def _value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def tally(contacts: Sequence[Contact]) -> dict[str, int]:
    """How many contacts of each kind (every kind of KINDS, in its order)."""
    counts = dict.fromkeys(KINDS, 0)
    for contact in contacts:
        counts[contact.kind] += 1
    return counts


# ----------------------------------------------------------------------------- the command
@dataclass
class AnatomyConfig:
    """`python -m pipelines.anatomy` (`make anatomy`): which test runs, where to write."""

    tracking_uri: str | None = None
    out_dir: str = str(REPO_ROOT / "reports")
    # test runs of these experiments (a world's runs once, whichever experiment found them)
    experiments: list[str] = field(
        default_factory=lambda: ["paper_table", "claims", "claims_code", "one_at_a_time"]
    )
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    worlds: list[str] | None = None  # None: every world of those experiments
    # a collisions.csv of an earlier anatomy: a run whose policy is not in this store keeps the
    # classification that file holds for its run id (when its count matches the run's log)
    earlier: str | None = None
    progress: bool = True


FILES = {"md": "collisions.md", "csv": "collisions.csv", "png": "figures/collisions.png"}
CONTACT_VALUES = ("dx_m", "dy_m", "closing_mps", "other_speed_mps")  # a Contact's floats, in order
CONTACT_COLUMNS = ("world", "method", "seed", "run_id", "episode", "kind", *CONTACT_VALUES)
# why a learned run was not replayed when its train run's policy is missing from the store
NO_POLICY = "its train run's policy is not in this store"


def check_anatomy_config(cfg: AnatomyConfig) -> None:
    """Refuse names that are not lcbench's, one line naming the key (before MLflow is read)."""
    for name in cfg.experiments:
        check_name("experiments", name)
    for method in cfg.methods:
        if method not in METHODS:
            raise ConfigError(f"methods: {method!r} is not a method; expected one of {METHODS}")
    for world in cfg.worlds or []:
        check_name("worlds", world)
    if cfg.earlier is not None and not Path(cfg.earlier).is_file():
        raise ConfigError(f"earlier: {cfg.earlier!r} is not a file (a collisions.csv)")


@dataclass
class RunAnatomy:
    """One test run's part of the table: its laps, collisions and contacts, or why none."""

    world: str
    method: str
    seed: int
    run_id: str
    laps: int
    collisions: int
    contacts: list[tuple[int, Contact]]  # (episode, contact)
    skipped: str | None = None
    carried: bool = False  # contacts read from `AnatomyConfig.earlier`, not replayed here


def collision_anatomy(cfg: AnatomyConfig, data=None) -> list[RunAnatomy]:
    """Every selected FINISHED test run with a collision, replayed and classified (runs
    without one count their laps); `data` is a `load_runs` result, read here when None."""
    from lcbench import tracking
    from lcbench.report.data import load_runs

    data = data or load_runs(cfg.tracking_uri, stages=("test",), progress=cfg.progress)
    runs = data.select("test", experiment=cfg.experiments, method=cfg.methods, world=cfg.worlds)
    runs = runs[runs["test_core"].isna()]  # a transfer test is the transfer report's
    runs = runs.drop_duplicates("config_hash", keep="last")
    client = tracking.connect(data.tracking_uri)
    earlier = read_contacts(Path(cfg.earlier)) if cfg.earlier else {}
    out = []
    bar = tqdm(list(runs.itertuples(index=False)), desc="replaying", disable=not cfg.progress)
    for run in bar:
        episodes = data.episodes_of([run.run_id]).set_index("step")
        logged = {int(step): row.to_dict() for step, row in episodes.iterrows()}
        total = int(sum(v.get("collisions", 0) for v in logged.values()))
        entry = RunAnatomy(
            run.world, run.method, int(run.seed), run.source_run_id, len(logged), total, []
        )
        out.append(entry)
        if total == 0:
            continue
        bar.set_postfix(world=run.world, method=run.method, seed=run.seed)
        make_policy, entry.skipped = _policy(client, run)
        if make_policy is None:
            _carry(entry, earlier.get(entry.run_id))
            continue
        replay = replay_run(env_config_of(run.options), make_policy, int(run.seed), logged)
        if replay.mismatch:
            entry.skipped = f"replay differs: {replay.mismatch}"
            continue
        entry.contacts = [
            (episode, c)
            for episode, lap in zip(replay.episodes, replay.contacts, strict=True)
            for c in lap
        ]
    absent = [e for e in out if e.skipped and e.skipped.startswith(NO_POLICY)]
    carried = sum(e.carried for e in out)
    if absent or carried:
        runs = len(absent) + carried
        log.info(
            "train policies not in this store: %d run%s, %d carried from the earlier file, %d"
            " not replayed (each one's MLflow detail at DEBUG)",
            runs,
            "" if runs == 1 else "s",
            carried,
            len(absent),
        )
    return out


def read_contacts(path: Path) -> dict[str, list[tuple[int, Contact]]]:
    """A collisions.csv (`write_anatomy`) read back: run id -> its (episode, contact) rows."""
    contacts: dict[str, list[tuple[int, Contact]]] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            contact = Contact(row["kind"], *(float(row[k]) for k in CONTACT_VALUES))
            contacts.setdefault(row["run_id"], []).append((int(row["episode"]), contact))
    return contacts


def _carry(entry: RunAnatomy, earlier: list[tuple[int, Contact]] | None) -> None:
    """An earlier replay's contacts for a run not replayable here, if they are all of its
    logged collisions (else it stays not replayed, saying so)."""
    if earlier is None:
        return
    if len(earlier) != entry.collisions:
        entry.skipped += f"; the earlier file has {len(earlier)} of its {entry.collisions}"
        return
    entry.contacts, entry.skipped, entry.carried = list(earlier), None, True


def _policy(client, run):
    """(`env -> policy`, None) as the test stage loads it, or (None, why not): a learned run's
    train run may lack its policy here (a store imported from the archive holds none)."""
    from lcbench import tracking
    from lcbench.stages.policy import method_policy

    try:
        return method_policy(run.method, int(run.seed), client, run.train_run_id), None
    except tracking.TrackingError as exc:  # the detail names this store's run ids: logged only
        log.debug("%s seed %s: %s", run.method, run.seed, first_line(exc))
        return None, NO_POLICY


def anatomy_table(entries: Sequence[RunAnatomy]) -> list[dict]:
    """Per (world, method): test laps and collisions of the runs, of those replayed, and the
    replayed collisions per kind."""
    groups: dict[tuple[str, str], list[RunAnatomy]] = {}
    for entry in entries:
        groups.setdefault((entry.world, entry.method), []).append(entry)
    rows = []
    for (world, method), group in groups.items():
        replayed = [e for e in group if e.skipped is None]
        counts = tally([c for e in replayed for _, c in e.contacts])
        rows.append(
            {
                "world": world,
                "method": method,
                "runs": len(group),
                "laps": sum(e.laps for e in group),
                "collisions": sum(e.collisions for e in group),
                "replayed_collisions": sum(len(e.contacts) for e in replayed),
                "not_replayed_runs": sum(e.skipped is not None for e in group),
                **counts,
            }
        )
    order = {m: i for i, m in enumerate(METHODS)}
    return sorted(rows, key=lambda r: (r["world"] != "default", r["world"], order[r["method"]]))


def write_anatomy(cfg: AnatomyConfig, entries: Sequence[RunAnatomy]) -> dict[str, Path]:
    """reports/collisions.md (the table, its kinds, the runs not replayed), collisions.csv (one
    row per classified collision) and figures/collisions.png (each row's kinds as shares)."""
    out = Path(cfg.out_dir)
    paths = {k: out / v for k, v in FILES.items()}
    rows = anatomy_table(entries)
    paths["md"].parent.mkdir(parents=True, exist_ok=True)
    paths["md"].write_text(_markdown(rows, entries))
    with paths["csv"].open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(CONTACT_COLUMNS)
        for e in entries:
            for episode, c in e.contacts:
                values = (c.dx, c.dy, c.closing_mps, c.other_speed_mps)
                writer.writerow(
                    [e.world, e.method, e.seed, e.run_id, episode, c.kind]
                    + [_decimals(v) for v in values]
                )
    _figure(rows, paths["png"])
    return paths


def _decimals(value: float) -> str:
    """A csv value to 3 decimals, a negative that rounds to zero written as 0.000: the sign of
    a value within rounding of zero is noise that would move the committed file."""
    text = f"{value:.3f}"
    return "0.000" if text == "-0.000" else text


def _markdown(rows: list[dict], entries: Sequence[RunAnatomy]) -> str:
    from lcbench.report.tables import to_markdown

    header = ["world", "method", "runs", "test laps", "collisions", "replayed", *KINDS]
    body = [
        [r["world"], METHOD_LABELS[r["method"]], r["runs"], r["laps"], r["collisions"]]
        + [r["replayed_collisions"]]
        + [_share(r[k], r["replayed_collisions"]) for k in KINDS]
        for r in rows
        if r["collisions"]
    ]
    safe = [f"{r['world']} {METHOD_LABELS[r['method']]}" for r in rows if not r["collisions"]]
    skipped = [e for e in entries if e.skipped]
    carried = [e for e in entries if e.carried]
    lines = [
        "# Collision anatomy: what the ego's test collisions were",
        "",
        "Every FINISHED test run with a collision (`python -m pipelines.anatomy`), its colliding "
        "laps driven again from the run's config, seed and policy; a lap counts only if its "
        "replay logs the collisions, lane changes, speed and distance the run logged. Each "
        "collision is classified from the state one simulation step before it, by the traffic "
        "car nearest the ego then (in units of the contact distance along and across the road): "
        f"who was changing lanes (centre over {CHANGING_M} m from the lane's centre), then "
        "where it was. Each kind's cell: count (share of the replayed collisions).",
        "",
        *[f"- `{k}`: {text}" for k, text in KINDS.items()],
        "",
        to_markdown(header, [[str(v) for v in row] for row in body]),
        "",
        f"No test collision: {', '.join(safe) or 'none'}.",
    ]
    if carried:
        one = len(carried) == 1
        runs = f"{len(carried)} {'run whose policy is' if one else 'runs whose policies are'}"
        lines += [
            "",
            f"Of the replayed collisions, {sum(len(e.contacts) for e in carried)} (of {runs}"
            " not in the store read) were classified by an earlier replay of the same runs and"
            " are carried from its collisions.csv.",
        ]
    if skipped:
        lines += ["", "Not replayed (their collisions are in `collisions`, not in the kinds):", ""]
        lines += [
            f"- {e.world} {e.method} seed {e.seed} ({e.run_id}): {e.skipped}" for e in skipped
        ]
    return "\n".join(lines) + "\n"


def _share(count: int, total: int) -> str:
    return f"{count} ({count / total:.0%})" if total and count else "0" if total else "—"


def _figure(rows: list[dict], path: Path) -> None:
    from lcbench.report.figures import plt, save_figure

    shown = [r for r in rows if r["replayed_collisions"]]
    fig, ax = plt.subplots(figsize=(10, 0.45 * max(len(shown), 2) + 2.2))
    colors = plt.get_cmap("tab10").colors
    labels = [f"{r['world']}, {METHOD_LABELS[r['method']]}" for r in shown]
    left = np.zeros(len(shown))
    for i, kind in enumerate(KINDS):
        share = np.array([r[kind] / r["replayed_collisions"] for r in shown])
        ax.barh(labels, share, left=left, color=colors[i % len(colors)], label=kind)
        left += share
    if not shown:
        ax.text(0.5, 0.5, "no replayed collisions", ha="center", transform=ax.transAxes)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of the replayed test collisions")
    rates = [f"{r['collisions'] / r['laps']:.2f}" for r in shown]
    for y, rate in enumerate(rates):
        ax.text(1.01, y, f"{rate}/lap", va="center", fontsize=9, transform=ax.get_yaxis_transform())
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=8)
    ax.set_title("What the ego's test collisions were (collisions per test lap at the right)")
    fig.tight_layout(rect=(0, 0.9 / fig.get_figheight(), 1, 1))
    save_figure(fig, path)
