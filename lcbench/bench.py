"""What `make bench` measures. Environment throughput: a full lap of `lcbench/LaneChange-v0`
per traffic core, and stock `highway-v0` with the same lanes, vehicle count and simulation
frequency, side by side. Training throughput: a short train stage (`training_throughput`), K
seeds trained together by `train_dqn` with either learner (`batched_training`), and the peer,
Stable-Baselines3's DQN with the same network on the same env (`sb3_throughput`, optional),
alternated with lcbench in rounds for the goals (`peer_rounds`), both exploring at one held rate.

Every function here is importable and returns plain numbers, so a section can be added next to
these without touching them; the `format_*` functions give the lines `python -m pipelines.bench`
prints.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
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


def forward_flop(batch: int, network: str = "paper") -> float:
    """Multiply-adds x 2 of one forward pass of docs/paper.md's network (valid convolutions), or
    of the published code's as Keras built it (`keras_as_run`: conv2 and conv3 over conv1's
    output read as a 64 x 42 image of 2 channels, 61 x 41 positions, a 7,503-wide flatten)."""
    from lcbench.agents.network import GRID_SHAPE, KERAS_CONV_OUT, KERAS_IMAGE, N_ACTIONS

    rows, cols = GRID_SHAPE
    conv1 = (rows - 3) * (cols - 1) * 64 * (1 * 4 * 2)
    if network == "keras_as_run":
        positions = KERAS_IMAGE[0] * KERAS_IMAGE[1]
        conv2 = positions * 64 * (2 * 4 * 2)
        conv3 = positions * 3 * 64
        flat = KERAS_CONV_OUT + 3
    else:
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


# ----------------------------------------------------------------------------- batched training
# K agents (seeds) trained in one process by `train_dqn`, the engine every train job uses
# (K = 1 is today's single-seed path), timed by part with its own Stopwatch; and the peer,
# Stable-Baselines3's DQN with the same network on the same env. CPU time is time.process_time
# of this process: the steadier figure while other work shares the machine.
BATCHED_PARTS = ("simulation", "acting", "memory", "update", "checkpoint", "other")
WARM_DECISIONS = 60  # the warm-up lap: every agent's two memories past half a batch (8 + 8)
SB3_INSTALL = "pip install 'stable-baselines3>=2.9,<3' (the dev extra: make setup installs it)"


@dataclass
class BatchedThroughput:
    """One measured `train_dqn` call: K agents, each `decisions / agents` decisions after a
    warm-up lap, every one of them with its round of updates; CPU seconds by part."""

    learner: str  # paper, code, BF16_LEARNER or one of FUSED_LEARNERS
    network: str
    agents: int
    decisions: int  # over all agents
    updates: int  # gradient steps over all agents
    updates_per_decision: int
    batch_size: int
    wall_s: float
    cpu_s: float
    cpu_parts: dict[str, float]  # BATCHED_PARTS
    tensor_bytes: int  # the learner's tensors: parameters, target, Adam, memories
    rss_bytes: int  # this process's resident memory after the call, the learner alive
    peak_rss_bytes: int  # this process's peak so far
    gemm_gflops: float = float("nan")  # this core's best matrix-product rate, right after
    precision: str = "float32"  # agent.precision
    kernels: str = "reference"  # agent.kernels

    @property
    def decisions_per_cpu_s(self) -> float:
        """Agent-decisions per CPU-second: total decisions / total CPU seconds."""
        return self.decisions / self.cpu_s if self.cpu_s > 0 else float("nan")

    @property
    def rounds(self) -> int:
        return self.updates // self.updates_per_decision

    @property
    def all_updated(self) -> bool:
        return self.updates == self.decisions * self.updates_per_decision

    def cpu_ms_per_decision(self, part: str | None = None) -> float:
        seconds = self.cpu_s if part is None else self.cpu_parts[part]
        return 1e3 * seconds / self.decisions if self.decisions else float("nan")

    def update_cpu_ms_per_round(self) -> float:
        """CPU ms of one agent's round of updates (one decision's: draw excluded)."""
        return 1e3 * self.cpu_parts["update"] / self.rounds if self.rounds else float("nan")


def learner_tensor_bytes(learner) -> int:
    """Bytes of a DQNLearner's tensors: online and target parameters, Adam's moments and step
    counts, and the memories (preallocated at `memory_size`, so this is a whole run's)."""
    tensors = [learner.online.flat, learner.target.flat]
    tensors += [learner.adam.exp_avg, learner.adam.exp_avg_sq, learner.adam.steps]
    tensors.append(learner.memory.memories)
    return sum(t.numel() * t.element_size() for t in tensors)


def process_memory() -> tuple[int, int]:
    """(resident, peak resident) bytes of this process (Linux /proc; else the peak twice)."""
    try:
        fields = dict(line.split(":", 1) for line in open("/proc/self/status").read().splitlines())
        return tuple(int(fields[key].split()[0]) * 1024 for key in ("VmRSS", "VmHWM"))
    except (OSError, KeyError, ValueError):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return peak, peak


def _seeded(cfg, seed: int):
    import copy

    out = copy.deepcopy(cfg)
    out.seed = seed
    return out


def batched_training(
    base,
    agents: int,
    decisions: int,
    seed: int = 0,
    learner: str = "paper",
    warm_decisions: int = WARM_DECISIONS,
) -> BatchedThroughput:
    """Train `agents` seeds (seed, seed + 1, ...) of config `base` together with `train_dqn`
    for about `decisions` decisions each, and time it.

    A warm-up lap first fills every agent's memories (its updates switched off by a batch no
    memory can hold, so it costs only the simulation); the measured lap resumes from its
    checkpoints through train_dqn's own resume, so every measured decision has its round of
    updates, as nearly all of a 35,000-decision run's do, and explores at the peer's rate
    (`peer_epsilon`). The lap is shortened to the decisions asked for; the measured call
    checkpoints once at its end (built and saved to memory, as the train stage's checkpoint is
    before its upload)."""
    import copy
    import io

    import torch

    from lcbench.agents.dqn import train_dqn
    from lcbench.process import configure_process
    from lcbench.timing import Stopwatch

    previous_threads = torch.get_num_threads()
    configure_process(base.threads)
    seeds = [seed + i for i in range(agents)]
    warm = copy.deepcopy(base)
    warm.agent.batch_size = 2 * warm.agent.memory_size + 2  # never ready: no updates
    warm.agent.updates_per_decision, warm.agent.update_batch = 1, None
    warm.env.lap_length_m = max(50.0, warm_decisions * METRES_PER_DECISION)
    warm.train.episodes = warm.train.checkpoint_every = 1
    warmed: dict[int, dict] = {}
    train_dqn(
        [_seeded(warm, s) for s in seeds],
        lambda agent, checkpoint, _records: warmed.__setitem__(agent, checkpoint),
        progress=False,
    )
    measured = copy.deepcopy(base)
    measured.agent = _held_epsilon(measured.agent, peer_epsilon(base))
    measured.env.lap_length_m = max(50.0, decisions * METRES_PER_DECISION)
    measured.train.episodes = measured.train.checkpoint_every = 2  # the warm lap + this one
    watch = Stopwatch()
    start = time.perf_counter()
    trained, _, timings = train_dqn(
        [_seeded(measured, s) for s in seeds],
        lambda _agent, checkpoint, _records: torch.save(checkpoint, io.BytesIO()),
        resumes=[warmed[a] for a in range(agents)],
        progress=False,
        watch=watch,
    )
    wall = time.perf_counter() - start
    rss, peak = process_memory()
    gflops = best_gemm_gflops()  # with the run's threads, in the load the run just had
    torch.set_num_threads(previous_threads)
    cpu = watch.cpu["total"]
    parts = {p: watch.cpu[p] for p in BATCHED_PARTS[:-1]}
    parts["other"] = cpu - sum(parts.values())
    return BatchedThroughput(
        learner=learner,
        network=base.agent.network,
        agents=agents,
        decisions=sum(t["decisions"] for t in timings),
        updates=sum(t["updates"] for t in timings),
        updates_per_decision=base.agent.updates_per_decision,
        batch_size=base.agent.batch_size,
        wall_s=wall,
        cpu_s=cpu,
        cpu_parts=parts,
        tensor_bytes=learner_tensor_bytes(trained),
        rss_bytes=rss,
        peak_rss_bytes=peak,
        gemm_gflops=gflops,
        precision=base.agent.precision,
        kernels=base.agent.kernels,
    )


def _mb(n: float) -> str:
    return f"{n / 2**20:.1f} MB"


def best_gemm_gflops(repeats: int = 3, seconds: float = 0.1) -> float:
    """The best of a few short `gemm_gflops` measurements: on a shared core a bound should use
    the rate the core reaches, not what a neighbour left of it."""
    return max(gemm_gflops(seconds=seconds) for _ in range(repeats))


def format_batched(results: list[BatchedThroughput]) -> list[str]:
    """One block per learner: per K the agent-decisions per CPU-second, the CPU shares by part,
    one agent's update round against its FLOP bound (at the matrix-product rate measured right
    after the run), and memory; then where batching paid, part by part."""
    lines = []
    for name in dict.fromkeys(r.learner for r in results):
        runs = [r for r in results if r.learner == name]
        first = runs[0]
        flop = PASSES_PER_UPDATE * forward_flop(first.batch_size, first.network)
        steps, size = first.updates_per_decision, first.batch_size // first.updates_per_decision
        products = "" if first.precision == "float32" else f", {first.precision} matrix products"
        products += "" if first.kernels == "reference" else f", {first.kernels} kernels"
        lines.append(
            f"{name} learner ({first.network} network{products}; per decision {steps} gradient"
            f" step{'s' * (steps > 1)} of {size} transition{'s' * (size > 1)} from one"
            f" {first.batch_size}-transition draw): {first.decisions // first.agents} decisions"
            " per agent after a warm-up lap"
        )
        base, previous = runs[0], None
        for r in runs:
            bound_ms = 1e3 * flop / (1e9 * r.gemm_gflops)
            rss = f"process RSS {_mb(r.rss_bytes)}, peak {_mb(r.peak_rss_bytes)}"
            if previous is not None and r.agents > previous.agents:
                grown = (r.rss_bytes - previous.rss_bytes) / (r.agents - previous.agents)
                rss += f" ({_mb(grown)} more per agent than K={previous.agents})"
            previous = r
            shares = ", ".join(f"{p} {100 * r.cpu_parts[p] / r.cpu_s:.0f}%" for p in BATCHED_PARTS)
            gain = r.decisions_per_cpu_s / base.decisions_per_cpu_s
            lines += [
                f"  K={r.agents}: {r.decisions_per_cpu_s:.1f} agent-decisions per CPU-second"
                f" ({gain:.2f}x K={base.agents}; {r.cpu_ms_per_decision():.2f} ms CPU per"
                f" agent-decision; {r.cpu_s:.1f} s CPU, {r.wall_s:.1f} s wall,"
                f" {r.decisions} decisions, {r.updates} updates)",
                f"    CPU shares: {shares}",
                f"    one agent's update round: {r.update_cpu_ms_per_round():.2f} ms CPU"
                f" (FLOP bound {bound_ms:.2f} ms: {PASSES_PER_UPDATE} passes x"
                f" {forward_flop(r.batch_size, r.network) / 1e6:.1f} MFLOP at this core's"
                f" best {r.gemm_gflops:.0f} GFLOP/s right after;"
                f" {r.update_cpu_ms_per_round() / bound_ms:.1f}x)",
                f"    memory: learner tensors {_mb(r.tensor_bytes)}"
                f" ({_mb(r.tensor_bytes / r.agents)} per agent: parameters, target, Adam,"
                f" memories at full size); {rss}",
            ]
            if not r.all_updated:
                lines.append("    (some measured decisions had no update: warm-up too short)")
        last = runs[-1]
        if last is not base:
            moved = ", ".join(
                f"{p} {base.cpu_ms_per_decision(p):.2f} -> {last.cpu_ms_per_decision(p):.2f}"
                for p in BATCHED_PARTS
            )
            lines.append(
                f"  CPU ms per agent-decision by part, K={base.agents} -> K={last.agents}: {moved}"
            )
    return lines


def mean_epsilon(cfg, decisions: int) -> float:
    """The mean exploration rate of the report's schedule over a run of `decisions` rounds."""
    from lcbench.agents.epsilon import epsilon_report

    e = cfg.agent.epsilon
    return sum(epsilon_report(n, e.start, e.decay, e.floor) for n in range(decisions)) / decisions


def peer_epsilon(cfg) -> float:
    """The exploration rate both lcbench's measured laps and SB3's are held at: a paper run's
    mean. Explored decisions are random lane changes, which lengthen a decision's simulation
    (a change lasts until the ego is settled), so two trainers compared at different rates
    would not do the same work: at the schedule's ε ≈ 1 of a run's first laps lcbench drove
    ~10% more simulation steps per decision than SB3 at 0.2 (2026-12-24)."""
    return mean_epsilon(cfg, sum(PAPER_RUN_DECISIONS) // 2)


def _held_epsilon(agent, epsilon: float):
    """The agent config with exploration held at `epsilon` (the report's schedule, no decay)."""
    import dataclasses

    from lcbench.config import EpsilonConfig

    held = EpsilonConfig(schedule="report", start=epsilon, decay=1.0, floor=epsilon)
    return dataclasses.replace(agent, epsilon=held)


@dataclass
class PeerThroughput:
    """Stable-Baselines3's DQN on the same env and network: its `learn` timed after a warm-up."""

    version: str
    decisions: int
    updates: int
    wall_s: float
    cpu_s: float
    simulation_cpu_s: float  # inside env.step / env.reset
    train_cpu_s: float  # inside DQN.train (sampling its buffer and the gradient step)
    exploration: float
    parameters: int  # of SB3's Q-network: lcbench's network's own

    @property
    def decisions_per_cpu_s(self) -> float:
        return self.decisions / self.cpu_s if self.cpu_s > 0 else float("nan")

    def cpu_ms_per_decision(self, seconds: float | None = None) -> float:
        return 1e3 * (self.cpu_s if seconds is None else seconds) / self.decisions


def _import_sb3():
    """stable_baselines3, or ImportError (it is optional: the dev extra)."""
    import stable_baselines3

    return stable_baselines3


def sb3_throughput(
    base, decisions: int, seed: int = 0, warm_decisions: int = WARM_DECISIONS
) -> PeerThroughput | None:
    """SB3's DQN with lcbench's LaneChangeQNet (as its Q-network: the features extractor is the
    whole network, SB3's head an identity), base's batch size, learning rate, discount, memory
    size and target copy interval, one gradient step per decision, on lcbench/LaneChange-v0
    with base's env (the lap shortened alike); None where SB3 is not installed.

    Its exploration is held at the mean ε of a 34,000-decision paper run: SB3 skips its forward
    pass when it explores, so at the bench's early ε ≈ 1 it would hardly ever act greedily."""
    try:
        sb3 = _import_sb3()
    except ImportError:
        return None
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from stable_baselines3.dqn.policies import DQNPolicy
    from torch import nn

    from lcbench.agents.network import LaneChangeQNet
    from lcbench.process import configure_process

    network = base.agent.network

    class LaneChangeFeatures(BaseFeaturesExtractor):
        def __init__(self, observation_space) -> None:
            super().__init__(observation_space, features_dim=3)
            self.net = LaneChangeQNet(network)

        def forward(self, observations: dict) -> torch.Tensor:
            return self.net(observations["grid"], observations["ego"])

    class LaneChangePolicy(DQNPolicy):
        def make_q_net(self):
            q_net = super().make_q_net()
            q_net.q_net = nn.Identity()  # the features are the Q-values
            return q_net

    clock = {"simulation": 0.0, "train": 0.0}

    class Timed(gym.Wrapper):
        def step(self, action):
            start = time.process_time()
            try:
                return self.env.step(action)
            finally:
                clock["simulation"] += time.process_time() - start

        def reset(self, **kwargs):
            start = time.process_time()
            try:
                return self.env.reset(**kwargs)
            finally:
                clock["simulation"] += time.process_time() - start

    previous_threads = torch.get_num_threads()
    configure_process(base.threads)
    lap = max(50.0, (warm_decisions + decisions) * METRES_PER_DECISION)
    env = Timed(gym.make(ENV_ID, config={**base.env.as_dict(), "lap_length_m": lap}))
    agent, epsilon = base.agent, peer_epsilon(base)
    model = DQN(
        LaneChangePolicy,
        env,
        learning_rate=agent.lr,
        buffer_size=agent.memory_size,
        learning_starts=warm_decisions,
        batch_size=agent.batch_size,
        tau=1.0,
        gamma=agent.gamma,
        train_freq=1,
        gradient_steps=agent.updates_per_decision,
        target_update_interval=agent.target_update_every,
        exploration_initial_eps=epsilon,
        exploration_final_eps=epsilon,
        policy_kwargs={"features_extractor_class": LaneChangeFeatures},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default makes /tmp/SB3-<date>
    model.learn(total_timesteps=warm_decisions)  # fills the buffer; not timed
    train = model.train

    def timed_train(*args, **kwargs):
        start = time.process_time()
        try:
            return train(*args, **kwargs)
        finally:
            clock["train"] += time.process_time() - start

    model.train = timed_train
    clock.update(simulation=0.0, train=0.0)
    updates_before = model._n_updates
    start, start_cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=decisions, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    torch.set_num_threads(previous_threads)
    env.close()
    return PeerThroughput(
        version=sb3.__version__,
        decisions=decisions,
        updates=model._n_updates - updates_before,
        wall_s=wall,
        cpu_s=cpu,
        simulation_cpu_s=clock["simulation"],
        train_cpu_s=clock["train"],
        exploration=epsilon,
        parameters=sum(p.numel() for p in model.q_net.parameters()),
    )


def format_peer(peer: PeerThroughput | None) -> list[str]:
    if peer is None:
        return [f"SB3 peer: skipped, stable_baselines3 is not installed ({SB3_INSTALL})"]
    rest = peer.cpu_s - peer.simulation_cpu_s - peer.train_cpu_s
    return [
        f"SB3 peer (stable-baselines3 {peer.version} DQN, lcbench's paper network as its"
        f" Q-network ({peer.parameters:,} parameters), the same env, batch, lr, gamma, memory"
        f" size and target copies; ε held at {peer.exploration:.2f}, a paper run's mean):",
        f"  {peer.decisions_per_cpu_s:.1f} decisions per CPU-second"
        f" ({peer.cpu_ms_per_decision():.2f} ms CPU per decision; {peer.cpu_s:.1f} s CPU,"
        f" {peer.wall_s:.1f} s wall, {peer.decisions} decisions, {peer.updates} updates)",
        f"  CPU ms per decision: simulation {peer.cpu_ms_per_decision(peer.simulation_cpu_s):.2f},"
        f" training step (buffer sample, update, target copy)"
        f" {peer.cpu_ms_per_decision(peer.train_cpu_s):.2f},"
        f" acting, buffer and bookkeeping {peer.cpu_ms_per_decision(rest):.2f}",
        "  not the same: SB3's loss is Huber with gradients clipped at norm 10 (lcbench: squared"
        " error, no clipping), one uniform memory (lcbench: two, half of each batch from each)",
    ]


@dataclass
class PeerRounds:
    """SB3 and lcbench's paper learner at each K, measured in alternating rounds: each round's
    agent-decisions per CPU-second by key ("sb3", or (learner, K) as in `GOALS`)."""

    rates: list[dict]

    def ratios(self, top, bottom) -> list[float]:
        return [r[top] / r[bottom] for r in self.rates]

    def ratio(self, top, bottom) -> float:
        """The median over rounds of each round's ratio."""
        return float(np.median(self.ratios(top, bottom)))


def peer_rounds(
    base,
    rounds: int,
    agents: Sequence[int],
    decisions: int,
    sb3_decisions: int,
    seed: int = 0,
    warm_decisions: int = WARM_DECISIONS,
) -> PeerRounds | None:
    """`rounds` rounds of SB3's DQN (`sb3_throughput`) and lcbench's paper learner at each K of
    `agents` (`batched_training`), in ABBA order; None where SB3 is not installed. Run once
    each, minutes apart, their ratio moves with this machine's drift (the peer's rate ranged
    63-120 decisions per CPU-second over five benches of 2026-12-24, more than lcbench's);
    within a round both meet the same machine, so the median of the rounds' ratios is the
    figure the goals use."""
    try:
        _import_sb3()
    except ImportError:
        return None

    def rate(key) -> float:
        if key == "sb3":
            run = sb3_throughput(base, sb3_decisions, seed, warm_decisions)
        else:
            run = batched_training(base, key[1], decisions, seed, "paper", warm_decisions)
        return run.decisions_per_cpu_s

    return PeerRounds(_alternating(["sb3", *(("paper", k) for k in agents)], rounds, rate))


def format_peer_rounds(result: PeerRounds | None) -> list[str]:
    if result is None or not result.rates:
        return []
    ks = [key[1] for key in result.rates[0] if key != "sb3"]
    lines = [
        f"SB3 and lcbench in {len(result.rates)} alternating rounds (agent-decisions per"
        " CPU-second; the goals below use the median of the rounds' ratios):"
    ]
    for index, rates in enumerate(result.rates):
        ours = ", ".join(f"K={k} {rates[('paper', k)]:.1f}" for k in ks)
        lines.append(f"  round {index + 1}: SB3 {rates['sb3']:.1f}, {ours}")
    for k in ks:
        each = ", ".join(f"{x:.2f}" for x in result.ratios(("paper", k), "sb3"))
        lines.append(
            f"  K={k} over SB3: median {result.ratio(('paper', k), 'sb3'):.2f}x (rounds: {each})"
        )
    return lines


# (what, numerator, denominator, goal): issue 11, by agent-decisions per CPU-second. Its "2.5x
# today's (and SB3's)" at K = 5: today's single-seed path was at SB3's parity when the issue was
# filed, and has since sped up itself (the compiled traffic core), so the ratio to K = 1 of the
# same run shows batching's own gain (no goal) and SB3, measured beside it, carries the goal.
GOALS = (
    ("K=1 paper learner over SB3", ("paper", 1), "sb3", 1.3),
    ("K=5 paper learner over K=1 (batching's own gain)", ("paper", 5), ("paper", 1), None),
    ("K=5 paper learner over SB3", ("paper", 5), "sb3", 2.5),
    ("K=5 code learner over K=1", ("code", 5), ("code", 1), 4.0),
)


# The batched sections' names for the speed modes, each beside the learner it modifies: the
# paper learner with agent.precision=bfloat16, and both learners with agent.kernels=fused
BF16_LEARNER = "paper_bf16"
FUSED_LEARNERS = {"paper_fused": "paper", "code_fused": "code"}


def _beside(
    results: list[BatchedThroughput], mode: str, base: str, label: str, sb3: float | None = None
) -> list[str]:
    """One line per K at which both `mode` and its `base` learner (called `label`) were
    measured, with the ratio to SB3's rate `sb3` if given."""
    rates = {(r.learner, r.agents): r.decisions_per_cpu_s for r in results}
    lines = []
    for (learner, k), rate in rates.items():
        if learner != mode or (base, k) not in rates:
            continue
        lines.append(
            f"  K={k}: {rate:.1f} agent-decisions per CPU-second, {rate / rates[base, k]:.2f}x"
            f" {label} at K={k}"
            + (
                f", {rate / rates[base, 1]:.2f}x {label} at K=1"
                if (base, 1) in rates and k != 1
                else ""
            )
            + (f", {rate / sb3:.2f}x SB3" if sb3 else "")
        )
    return lines


def format_precision(results: list[BatchedThroughput], native: bool) -> list[str]:
    """The bfloat16 mode beside float32 at each K both were measured at: reported apart, since
    no goal counts it (the issue's goals are float32's). `native`: whether this CPU has
    bfloat16 units (`network.native_bfloat16`), without which the mode is slower, not faster."""
    lines = _beside(results, BF16_LEARNER, "paper", "float32")
    if not lines:
        return []
    return [
        "bfloat16 matrix products (agent.precision=bfloat16, an optional speed mode, never the"
        " reference's; no goal counts it):",
        "  this CPU "
        + (
            "has bfloat16 units (AVX-512 BF16 or AMX)"
            if native
            else "has no bfloat16 units: torch emulates them, so the mode is slower here"
        ),
        *lines,
    ]


def format_kernels(results: list[BatchedThroughput], peer: PeerThroughput | None) -> list[str]:
    """agent.kernels=fused beside the reference kernels of the same learner at each K (and
    beside SB3 where it was measured): float32, but other rounding than every committed run,
    so reported apart from the goals' lines, which are the reference's."""
    sb3 = peer.decisions_per_cpu_s if peer is not None else None
    lines = []
    for mode, base in FUSED_LEARNERS.items():
        found = _beside(results, mode, base, "reference", sb3 if base == "paper" else None)
        if found:
            lines += [f"  {mode} ({base} learner):", *(f"  {line}" for line in found)]
    if not lines:
        return []
    return [
        "Fused kernels (agent.kernels=fused: the paper network's conv2 as shifted row products,"
        " torch's fused Adam; float32, other rounding, never the reference's):",
        *lines,
    ]


@dataclass
class TrainingRounds:
    """Two training setups measured in alternating rounds: each round's `batched_training`
    run by key, and the second key's CPU per agent-decision over the first's."""

    label: str  # what was measured, e.g. "paper learner K=5"
    keys: tuple  # (the base, the other)
    runs: list[dict[object, BatchedThroughput]]  # one per round

    def ratios(self, part: str | None = None) -> list[float]:
        """Each round's CPU per agent-decision (of `part`, else all of it) of the other
        setup over the base's."""
        base, other = self.keys
        return [
            r[other].cpu_ms_per_decision(part) / r[base].cpu_ms_per_decision(part)
            for r in self.runs
        ]

    def ratio(self, part: str | None = None) -> float:
        """The median over rounds of each round's ratio."""
        return float(np.median(self.ratios(part)))

    def median_ms(self, key, part: str | None = None) -> float:
        return float(np.median([r[key].cpu_ms_per_decision(part) for r in self.runs]))


def kernel_rounds(
    reference,
    fused,
    agents: int,
    rounds: int,
    decisions: int,
    seed: int = 0,
    learner: str = "paper",
    warm_decisions: int = WARM_DECISIONS,
) -> TrainingRounds:
    """`rounds` rounds of whole training runs (`batched_training`, `agents` seeds, `decisions`
    each) with the Configs `reference` and `fused` (the same but for agent.kernels), in ABBA
    order. Sections of a bench run minutes apart, and this machine's speed drifts by more than
    the fused kernels' gain between them, so the two alternate; and they are whole training
    runs, not update rounds back to back: those keep the networks, Adam's moments and the last
    round's tensors in the caches, which training's laps evict between two rounds, and so
    misjudged changes before (README, Speed)."""
    configs = {"reference": reference, "fused": fused}
    runs = _alternating(
        list(configs),
        rounds,
        lambda kernels: batched_training(
            configs[kernels], agents, decisions, seed, learner, warm_decisions
        ),
    )
    return TrainingRounds(f"{learner} learner K={agents}", tuple(configs), runs)


def agents_rounds(
    base,
    pair: tuple[int, int],
    rounds: int,
    decisions: int,
    seed: int = 0,
    warm_decisions: int = WARM_DECISIONS,
) -> TrainingRounds:
    """`rounds` rounds of whole training runs of Config `base` (the paper learner) with the two
    agent counts of `pair`, in ABBA order: whether K agents in one process cost less per
    agent-decision than fewer, which is what pooling configurations into one job rests on
    (`make reproduce` pools up to the K this measured to pay)."""
    runs = _alternating(
        list(pair),
        rounds,
        lambda k: batched_training(base, k, decisions, seed, "paper", warm_decisions),
    )
    return TrainingRounds("paper learner", tuple(pair), runs)


def _alternating(keys: list, rounds: int, measure: Callable) -> list[dict]:
    """`rounds` rounds of `measure(key)` for every key, in ABBA order (the order reversed
    every other round, so a drift within a round falls on both sides alike): one dict per
    round, key -> what `measure` returned."""
    out = []
    for index in range(rounds):
        out.append({key: measure(key) for key in (keys if index % 2 == 0 else keys[::-1])})
    return out


@contextlib.contextmanager
def _process_threads(threads: int) -> Iterator[None]:
    """`configure_process(threads)` inside the block, torch's thread count as it was after."""
    import torch

    from lcbench.process import configure_process

    previous = torch.get_num_threads()
    configure_process(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _round_ms(learner, agents: int, rounds: int) -> float:
    """CPU ms of one of `rounds` update rounds of all `agents` agents of `learner`."""
    everyone = list(range(agents))
    start = time.process_time()
    for _ in range(rounds):
        learner.update(everyone)
    return 1e3 * (time.process_time() - start) / rounds


def _on_random_memories(configs: dict, agents: int, seed: int) -> dict:
    """One DQNLearner of `agents` agents per AgentConfig in `configs`, all on the same
    memories of random grids (a round's cost does not depend on the values), enough for a
    batch from each."""
    import torch

    from lcbench.agents.dqn import DQNLearner
    from lcbench.agents.network import GRID_SHAPE
    from lcbench.agents.replay import Transitions

    learners = {
        name: DQNLearner(c, [seed + i for i in range(agents)]) for name, c in configs.items()
    }
    g = torch.Generator().manual_seed(seed)
    everyone = list(range(agents))
    batch_size = max(c.batch_size for c in configs.values())
    for _ in range(4 * batch_size):
        grid = (torch.rand(agents, *GRID_SHAPE, generator=g) < 0.1).float()
        ego = torch.rand(agents, 3, generator=g)
        batch = Transitions(
            grid=grid,
            ego=ego,
            action=torch.randint(3, (agents,), generator=g),
            reward=torch.rand(agents, generator=g),
            next_grid=grid.roll(1, dims=1),
            next_ego=ego,
            terminated=torch.zeros(agents, dtype=torch.bool),
        )
        for one in learners.values():
            one.store(batch, everyone)
    return learners


# What `update_round_probe` times by default: the paper learner's round at K = 5, a
# paper-table job's (~80% of its CPU is update rounds).
PROBE_AGENTS, PROBE_BLOCKS, PROBE_ROUNDS = 5, 5, 6
PROBE_UNIT = (
    f"ms CPU per agent of one update round of K = {PROBE_AGENTS} default (paper) learners on"
    " random memories (lcbench.bench.update_round_probe): this machine's speed at the time"
)


def update_round_probe(
    cfg,
    agents: int = PROBE_AGENTS,
    blocks: int = PROBE_BLOCKS,
    rounds: int = PROBE_ROUNDS,
    seed: int = 0,
    threads: int = 1,
) -> float:
    """This machine's speed now: the median over `blocks` blocks of `rounds` update rounds of
    the CPU ms per agent of one round of `agents` learners (AgentConfig `cfg`) on random
    memories. The same code's round has taken a third longer in one hour than in another
    here (3.8 -> 5.2-5.7 ms per agent in training runs of 2026-12-24), so a sweep's wall
    time is read beside this: `pipelines.reproduce` records it before and after each stage."""
    with _process_threads(threads):
        learner = _on_random_memories({"probe": cfg}, agents, seed)["probe"]
        _round_ms(learner, agents, 1)  # warm: first calls allocate and compile
        times = [_round_ms(learner, agents, rounds) / agents for _ in range(blocks)]
    return float(np.median(times))


def format_probe(ms: float, when: str) -> str:
    return (
        f"Machine probe at the {when} (as make reproduce's timing file records it around each"
        f" sweep): {ms:.2f} {PROBE_UNIT}"
    )


def format_kernel_rounds(results: list[TrainingRounds]) -> list[str]:
    return _rounds_section(
        "Fused against reference kernels in alternating training runs (batched_training, as"
        " above, {rounds} rounds in ABBA order; medians of CPU ms per agent-decision, and of"
        " the rounds' fused/reference ratios, whole and update):",
        results,
        lambda r: ("reference", "fused"),
    )


def format_agents_rounds(results: list[TrainingRounds]) -> list[str]:
    return _rounds_section(
        "More agents per process, what pooling configurations into one job rests on (the paper"
        " learner in alternating training runs, {rounds} rounds in ABBA order; medians of CPU"
        " ms per agent-decision, and of the rounds' ratios, whole and update):",
        results,
        lambda r: (f"K={r.keys[0]}", f"K={r.keys[1]}"),
    )


def _rounds_section(header: str, results: list[TrainingRounds], names: Callable) -> list[str]:
    """`header` (its {rounds} filled in), then one `_rounds_line` per result, its two setups
    named by `names(result)`; nothing if there are no results."""
    if not results:
        return []
    lines = [_rounds_line(r, *names(r)) for r in results]
    return [header.format(rounds=len(results[0].runs)), *lines]


def _rounds_line(r: TrainingRounds, base: str, other: str) -> str:
    each = ", ".join(f"{x:.3f}" for x in r.ratios())
    return (
        f"  {r.label}: {base} {r.median_ms(r.keys[0]):.2f} ms, {other}"
        f" {r.median_ms(r.keys[1]):.2f} ms: {r.ratio():.3f}x (rounds: {each});"
        f" update {r.ratio('update'):.3f}x"
    )


def format_goals(
    results: list[BatchedThroughput],
    peer: PeerThroughput | None,
    rounds: PeerRounds | None = None,
) -> list[str]:
    """Each goal's ratio and whether it is met; a goal whose runs are missing says so. A goal
    against SB3 takes the median of the alternating `rounds` where they measured it."""
    rates = {(r.learner, r.agents): r.decisions_per_cpu_s for r in results}
    if peer is not None:
        rates["sb3"] = peer.decisions_per_cpu_s
    paired = set(rounds.rates[0]) if rounds is not None and rounds.rates else set()
    lines = ["Goals (issue 11), by agent-decisions per CPU-second:"]
    for what, top, bottom, goal in GOALS:
        wanted = "" if goal is None else f"goal >= {goal}x"
        if bottom == "sb3" and {top, bottom} <= paired:
            ratio = rounds.ratio(top, bottom)
            what = f"{what} (median of {len(rounds.rates)} rounds)"
        elif top not in rates or bottom not in rates:
            lines.append(f"  {what}: not measured" + (f" ({wanted})" if wanted else ""))
            continue
        else:
            ratio = rates[top] / rates[bottom]
        if goal is None:
            lines.append(f"  {what}: {ratio:.2f}x")
            continue
        verdict = "met" if ratio >= goal else "not met"
        lines.append(f"  {what}: {ratio:.2f}x (goal >= {goal}x): {verdict}")
    return lines
