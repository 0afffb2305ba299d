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
    dt = 1.0 / env.config["simulation_frequency"]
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
        observe_s_per_decision=_observe_cost(env._observe),
    )
    result.notes.append(f"{env.traffic.params.vehicles_count} traffic vehicles")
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
