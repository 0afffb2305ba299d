"""Environment throughput: a full lap of `lcbench/LaneChange-v0` per traffic core, and stock
`highway-v0` with the same lanes, vehicle count and simulation frequency, side by side.

Every function here is importable and returns plain numbers, so another section (for example
training throughput) can be added next to these without touching them; `format_result` (per
run) and `format_comparison` (ratios) give the lines `python -m pipelines.bench` prints.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

import lcbench  # noqa: F401  (registers lcbench/LaneChange-v0)
from lcbench.env import ENV_ID


@dataclass
class Throughput:
    """What one measured run did and how long it took (env.step calls only).

    wall_s is what the issue asks for; cpu_s (this process's CPU time over the same calls) is
    printed beside it because the machine is shared and wall time varies with its load.
    """

    name: str
    decisions: int
    sim_steps: int
    wall_s: float
    cpu_s: float = float("nan")
    distance_m: float = 0.0
    full_lap: bool = False
    observe_s_per_decision: float = float("nan")
    notes: list[str] = field(default_factory=list)

    @property
    def decisions_per_s(self) -> float:
        return self.decisions / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def steps_per_s(self) -> float:
        return self.sim_steps / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def observe_share(self) -> float:
        """Fraction of the step time that building the observation takes."""
        return self.observe_s_per_decision * self.decisions_per_s


def lane_policy(seed: int, p_change: float = 0.2):
    """A fixed, seeded stream of decisions (mostly keep, some left/right), equal for all runs."""
    rng = np.random.default_rng(seed)
    p = [1.0 - p_change, p_change / 2, p_change / 2]

    def act(_observation) -> int:
        return int(rng.choice(3, p=p))

    return act


def _observe_cost(observe, repeats: int = 200) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        observe()
    return (time.perf_counter() - start) / repeats


def lap_throughput(
    traffic_core: str,
    seed: int = 0,
    config: dict | None = None,
    max_decisions: int | None = None,
    p_change: float = 0.2,
) -> Throughput:
    """Drive one lap (or max_decisions of it) of lcbench/LaneChange-v0 with `lane_policy`."""
    env = gym.make(ENV_ID, config={**(config or {}), "traffic_core": traffic_core}).unwrapped
    observation, _ = env.reset(seed=seed)
    policy = lane_policy(seed, p_change)
    decisions = steps = 0
    wall = cpu = 0.0
    truncated = False
    dt = 1.0 / env.params.simulation_frequency
    while not truncated and (max_decisions is None or decisions < max_decisions):
        action = policy(observation)
        start, start_cpu = time.perf_counter(), time.process_time()
        observation, _, terminated, truncated, info = env.step(action)
        wall += time.perf_counter() - start
        cpu += time.process_time() - start_cpu
        decisions += 1
        steps += int(round(info["period_s"] / dt))
        if terminated:
            observation, _ = env.reset()
    result = Throughput(
        name=f"lcbench/LaneChange-v0, traffic_core={traffic_core}",
        decisions=decisions,
        sim_steps=steps,
        wall_s=wall,
        cpu_s=cpu,
        distance_m=float(info["distance_m"]),
        full_lap=bool(truncated),
        observe_s_per_decision=_observe_cost(env.observation_type.observe),
    )
    result.notes.append(f"{env.traffic.params.vehicles_count} traffic vehicles")
    sumo_s = getattr(env.traffic, "sumo_seconds", None)  # the SUMO core's libsumo stepping
    if sumo_s is not None:
        result.notes.append(
            f"SUMO's own step (libsumo simulationStep): {sumo_s:.2f} s of the {wall:.2f} s;"
            " the rest is lcbench's ego, observation, reward and the Python calls into SUMO"
        )
    env.close()
    return result


def vehicles_count(config: dict | None = None) -> int:
    """The traffic count lcbench/LaneChange-v0 keeps around the ego with this config."""
    env = gym.make(ENV_ID, config=config or {}).unwrapped
    env.reset(seed=0)
    count = env.traffic.params.vehicles_count
    env.close()
    return count


def highway_v0_throughput(
    vehicles: int, decisions: int, seed: int = 0, lanes: int = 3, frequency: int = 15
) -> Throughput:
    """Stock highway-v0 (its Kinematics observation, IDLE actions), resetting after crashes."""
    env = gym.make(
        "highway-v0",
        config={
            "lanes_count": lanes,
            "vehicles_count": vehicles,
            "simulation_frequency": frequency,
            "policy_frequency": 1,
            "duration": 40,
        },
    ).unwrapped
    env.reset(seed=seed)
    idle = env.action_type.actions_indexes["IDLE"]
    wall = cpu = 0.0
    episodes = 1
    distance = 0.0
    for _ in range(decisions):
        x0 = float(env.vehicle.position[0])
        start, start_cpu = time.perf_counter(), time.process_time()
        _, _, terminated, truncated, _ = env.step(idle)
        wall += time.perf_counter() - start
        cpu += time.process_time() - start_cpu
        distance += float(env.vehicle.position[0]) - x0
        if terminated or truncated:
            env.reset()
            episodes += 1
    result = Throughput(
        name=f"highway-v0 ({lanes} lanes, vehicles_count={vehicles}, {frequency} Hz, 1 decision/s)",
        decisions=decisions,
        sim_steps=decisions * frequency,
        wall_s=wall,
        cpu_s=cpu,
        distance_m=distance,
        observe_s_per_decision=_observe_cost(env.observation_type.observe),
    )
    result.notes.append(f"{episodes} episode(s) of at most 40 decisions; resets not timed")
    env.close()
    return result


FAIRNESS_NOTES = (
    "Where the equal-traffic comparison is unfair:",
    "- against lcbench: its window keeps every vehicle within [-150, 350] m of the ego for the"
    " whole lap, so all of them interact (more neighbours, MOBIL gains and collision"
    " candidates per car) while highway-v0 places its vehicles in a column ahead of the ego"
    " and never refills them; lcbench also recycles the vehicles that leave its window.",
    "- against lcbench: a decision lasts at least 1 s and until the ego is settled in its lane"
    " (lane changes make it longer), highway-v0's exactly 1 s (15 steps); steps/s compares"
    " the simulation per step.",
    "- against highway-v0: its default Kinematics observation builds pandas frames every"
    " decision (its observe share is printed); the paper's grid needs only numpy.",
    "- against highway-v0: its IDLE ego crashes now and then and the episode restarts; resets"
    " are not timed, but a fresh column of traffic is again spread ahead of the ego.",
    "- both: traffic is highway-env's IDM/MOBIL with its parameters at 15 Hz; the stock core"
    " and highway-v0 step it with the same Road code, so their difference is the scene.",
)


def format_result(result: Throughput) -> list[str]:
    """The lines for one measured run."""
    lap = "full lap" if result.full_lap else f"{result.decisions} decisions"
    return [
        result.name,
        f"  {lap}: {result.distance_m:.0f} m, {result.decisions} decisions, "
        f"{result.sim_steps} sim steps in {result.wall_s:.2f} s wall ({result.cpu_s:.2f} s CPU)",
        f"  {result.decisions_per_s:.1f} decisions/s, {result.steps_per_s:.0f} sim steps/s; "
        f"observation {1e3 * result.observe_s_per_decision:.3f} ms/decision "
        f"({100 * result.observe_share:.1f}% of step time)",
        *(f"  {note}" for note in result.notes),
    ]


def format_comparison(fast: Throughput, stock: Throughput, highway: Throughput) -> list[str]:
    """Lap times at each run's rate and the ratios, then where the comparison is unfair."""
    lines = []
    if fast.full_lap:
        lines.append(
            f"One lap ({fast.decisions} decisions, {fast.sim_steps} sim steps, as the fast core"
            " drove it) at each run's rate:"
        )
        for result in (fast, stock, highway):
            lines.append(
                f"  {result.name}: {fast.sim_steps / result.steps_per_s:.2f} s by sim steps/s,"
                f" {fast.decisions / result.decisions_per_s:.2f} s by decisions/s"
            )
    for other, label in ((highway, "highway-v0"), (stock, "the stock core")):
        cpu_ratio = (other.cpu_s / other.decisions) / (fast.cpu_s / fast.decisions)
        lines.append(
            f"Fast core over {label}: {fast.decisions_per_s / other.decisions_per_s:.1f}x"
            f" decisions/s, {fast.steps_per_s / other.steps_per_s:.1f}x sim steps/s"
            f" (by CPU time per decision: {cpu_ratio:.1f}x)"
        )
    lines.extend(FAIRNESS_NOTES)
    return lines


def format_sumo(fast: Throughput, sumo: Throughput) -> list[str]:
    """The SUMO core beside the fast core of the same run."""
    laps = "laps" if fast.full_lap and sumo.full_lap else "runs"
    rate = sumo.decisions_per_s / fast.decisions_per_s
    cpu = (fast.cpu_s / fast.decisions) / (sumo.cpu_s / sumo.decisions)
    return [
        f"SUMO core beside the fast core ({laps} of their own traffic, the same policy):"
        f" {sumo.wall_s:.2f} s vs {fast.wall_s:.2f} s wall, {sumo.decisions_per_s:.0f} vs"
        f" {fast.decisions_per_s:.0f} decisions/s ({rate:.2f}x; by CPU time per decision:"
        f" {cpu:.2f}x)",
    ]


# ----------------------------------------------------------------------------- training
PAPER_RUN_DECISIONS = (33_000, 35_000)  # 100 laps of ~330-350 decisions, one update each
METRES_PER_DECISION = 6946.0 / 330.0  # the paper's lap over its decisions per lap
PASSES_PER_UPDATE = 4  # online forward, target forward, backward (~2 passes)
ISSUE_FLOP_BOUND_MS = 2.0  # issue 4's estimate for this CPU


@dataclass
class TrainingThroughput:
    """A short DQN training stage (`train_stage`: TorchRL, MLflow) and where its time went.

    `parts` are wall seconds of the whole stage by part; CPU figures are this process's CPU
    time, the steadier measure while other work shares the machine.
    """

    decisions: int
    updates: int
    episodes: int
    wall_s: float
    cpu_s: float
    update_ms: float
    update_cpu_ms: float
    rest_cpu_s_per_decision: float  # everything but the updates, per decision, inside train_dqn
    parts: dict[str, float]
    forward_flop: float  # one forward pass of the network at the training batch
    batch_size: int
    gemm_gflops: float  # this core's float32 matrix-product rate, measured beside the run
    store_setup_s: float = 0.0  # creating the temp store's schema, before the stage: not counted

    @property
    def decisions_per_s(self) -> float:
        return self.decisions / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def decisions_per_cpu_s(self) -> float:
        return self.decisions / self.cpu_s if self.cpu_s > 0 else float("nan")

    @property
    def flop_bound_ms(self) -> float:
        return 1e3 * PASSES_PER_UPDATE * self.forward_flop / (1e9 * self.gemm_gflops)

    def projected_s(self, decisions: int, update_cpu_ms: float | None = None) -> float:
        """CPU seconds of a run of `decisions` decisions with one update each, on one core."""
        per_update = self.update_cpu_ms if update_cpu_ms is None else update_cpu_ms
        return decisions * (self.rest_cpu_s_per_decision + 1e-3 * per_update)

    def projected_wall_s(self, decisions: int) -> float:
        """`projected_s` scaled by this run's wall over CPU time (load from other processes)."""
        return self.projected_s(decisions) * self.wall_s / self.cpu_s


def forward_flop(batch: int) -> float:
    """Multiply-adds x 2 of one forward pass of docs/paper.md's network (valid convolutions)."""
    from lcbench.agents.network import GRID_SHAPE, N_ACTIONS

    rows, cols = GRID_SHAPE
    conv1 = (rows - 3) * (cols - 1) * 64 * (1 * 4 * 2)
    conv2 = (rows - 6) * (cols - 2) * 64 * (64 * 4 * 2)
    conv3 = (rows - 6) * (cols - 2) * 3 * 64
    flat = 3 * (rows - 6) * (cols - 2) + 3
    head = flat * 256 + 256 * 64 + 64 * N_ACTIONS
    return 2.0 * batch * (conv1 + conv2 + conv3 + head)


def gemm_gflops(size: int = 512, seconds: float = 0.3) -> float:
    """float32 matrix-product rate of this process (its torch threads), by CPU time."""
    import torch

    a, b = torch.rand(size, size), torch.rand(size, size)
    a @ b
    reps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        a @ b
        reps += 1
    return 2.0 * size**3 * reps / (time.process_time() - start) / 1e9


def training_throughput(
    decisions: int = 300,
    seed: int = 0,
    env: dict | None = None,
    episodes: int = 2,
    threads: int = 1,
    store_dir: str | None = None,
) -> TrainingThroughput:
    """Train DQN (paper network and hyperparameters) for `episodes` laps of about
    `decisions / episodes` decisions each, checkpointing after every lap, into a temp SQLite
    MLflow store; the lap is shortened so that the run stays short, the density is the env's."""
    import tempfile

    import torch

    from lcbench import tracking
    from lcbench.config import Config, validate
    from lcbench.env import EnvConfig
    from lcbench.stages import train_stage

    cfg = Config()
    cfg.env = EnvConfig.from_dict({**cfg.env.as_dict(), **(env or {})})
    cfg.env.lap_length_m = max(50.0, decisions / episodes * METRES_PER_DECISION)
    cfg.train.episodes, cfg.train.checkpoint_every, cfg.train.test_after = episodes, 1, False
    cfg.seed, cfg.threads, cfg.progress = seed, threads, False
    cfg.tracking.experiment = "bench"
    validate(cfg)
    previous_threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(dir=store_dir) as tmp:
        uri = f"sqlite:///{tmp}/mlflow.db"
        start = time.perf_counter()
        client = tracking.connect(uri)  # a new store's schema: once per store, not per run
        experiment_id = tracking.ensure_experiment(client, "bench", uri)
        store_s = time.perf_counter() - start
        labels = tracking.run_labels(cfg, env_name="bench")
        start, start_cpu = time.perf_counter(), time.process_time()
        result = train_stage(cfg, client, experiment_id, labels, progress=False)
        wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    gflops = gemm_gflops()  # with the run's thread count, before restoring the caller's
    torch.set_num_threads(previous_threads)
    t = result.timing
    seconds = t["seconds"]
    in_checkpoints = t["tracking_seconds_in_checkpoints"]
    parts = {
        "simulation": t["share_simulation"] * seconds,
        "acting, memories, bookkeeping": t["share_plumbing"] * seconds,
        "gradient updates": t["share_update"] * seconds,
        "checkpoints (build, torch.save)": t["share_checkpoint"] * seconds - in_checkpoints,
        "MLflow (every store call)": t["tracking_seconds"],
    }
    parts["other (env, agent and run setup, bookkeeping)"] = wall - sum(parts.values())
    update_cpu_s = t["update_cpu_ms"] * t["updates"] / 1e3
    return TrainingThroughput(
        decisions=t["decisions"],
        updates=t["updates"],
        episodes=episodes,
        wall_s=wall,
        cpu_s=cpu,
        update_ms=t["update_ms"],
        update_cpu_ms=t["update_cpu_ms"],
        rest_cpu_s_per_decision=(t["cpu_seconds"] - update_cpu_s) / t["decisions"],
        parts=parts,
        forward_flop=forward_flop(cfg.agent.batch_size),
        batch_size=cfg.agent.batch_size,
        gemm_gflops=gflops,
        store_setup_s=store_s,
    )


def format_training(result: TrainingThroughput) -> list[str]:
    """Rates, per-update cost, shares, the projected paper run and the FLOP bound."""
    r = result
    lines = [
        f"DQN training (paper network and hyperparameters, TorchRL, MLflow on SQLite),"
        f" {r.episodes} short laps:",
        f"  {r.decisions} decisions, {r.updates} updates in {r.wall_s:.2f} s wall"
        f" ({r.cpu_s:.2f} s CPU): {r.decisions_per_s:.1f} decisions/s wall,"
        f" {r.decisions_per_cpu_s:.1f} decisions per CPU-second (the train stage;"
        f" creating the store's schema before it took {r.store_setup_s:.1f} s)",
        f"  per update (batch {r.batch_size}): {r.update_cpu_ms:.2f} ms CPU"
        f" ({r.update_ms:.2f} ms wall)",
        "  share of wall time:",
    ]
    for name, seconds in r.parts.items():
        lines.append(f"    {name}: {100 * seconds / r.wall_s:.1f}% ({seconds:.2f} s)")
    lo, hi = PAPER_RUN_DECISIONS
    lines += [
        f"  projected 100-episode paper run ({lo:,}-{hi:,} decisions, one update each) on one"
        f" core: {r.projected_s(lo) / 60:.1f}-{r.projected_s(hi) / 60:.1f} min"
        f" (by CPU time: {1e3 * r.rest_cpu_s_per_decision:.2f} ms per decision besides its"
        f" update + {r.update_cpu_ms:.2f} ms per update; the full memories' checkpoints,"
        " ~45 MB every 5 episodes, come on top); at this run's wall rate, shared machine"
        f" and all: {r.projected_wall_s(lo) / 60:.1f}-{r.projected_wall_s(hi) / 60:.1f} min",
        f"  FLOP bound: {PASSES_PER_UPDATE} passes x {r.forward_flop / 1e6:.1f} MFLOP per"
        f" forward at batch {r.batch_size} = {PASSES_PER_UPDATE * r.forward_flop / 1e6:.0f}"
        f" MFLOP per update; at this core's measured matrix-product rate"
        f" ({r.gemm_gflops:.0f} GFLOP/s) {r.flop_bound_ms:.2f} ms, issue 4's estimate"
        f" ~{ISSUE_FLOP_BOUND_MS:.0f} ms; measured {r.update_cpu_ms:.2f} ms"
        f" ({r.update_cpu_ms / r.flop_bound_ms:.1f}x the bound)",
        f"  the paper run at the bound: {r.projected_s(lo, r.flop_bound_ms) / 60:.1f}-"
        f"{r.projected_s(hi, r.flop_bound_ms) / 60:.1f} min; at issue 4's ~2 ms:"
        f" {r.projected_s(lo, ISSUE_FLOP_BOUND_MS) / 60:.1f}-"
        f"{r.projected_s(hi, ISSUE_FLOP_BOUND_MS) / 60:.1f} min",
    ]
    return lines
