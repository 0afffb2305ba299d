"""What a job is expected to cost, in CPU seconds, before it runs: so a sweep can start its
longest jobs first and fill the cores with the short ones after (longest-first scheduling).

A rough model from measured figures (AMD EPYC, 2026-12), good for ranking jobs and for an ETA
before a point of a kind has finished, never for a result: a wrong constant only changes the
order the jobs run in. Per agent and decision:

- a lap is ~0.051 decisions per metre (the paper table's train runs: 35,000-39,000 decisions
  in 100 laps of 6,946 m);
- acting and bookkeeping ~0.5 ms, and the traffic core's simulation: the fast core's ~0.5 ms
  (a baseline's 10 test laps take 3.3-4.8 CPU-s), SUMO's ~3 ms (its train runs cost ~1.4x
  the fast core's), the stock highway-env one ~20 ms (make bench: 41x the fast core);
- a gradient step of b transitions costs a + b x c ms, by network: the paper network's
  ~0.70 + 0.244 b (4.6 ms at batch 16 in the paper table's K = 5 jobs, ~15 ms for
  `code_updates`' 16 single-transition steps), the published code's Keras network's
  ~4.2 + 3.2 b (~56 ms at batch 16, `keras_network`; 80-200 ms per decision for the code
  learner's 16 single-transition steps, by the code's version).

tests/test_sweeper.py checks the model against the committed runs' CPU per agent-decision.
Batching K seeds in a job makes each agent cheaper (README, Speed) and bfloat16 or the fused
kernels change the step's cost; the model leaves those out: it ranks the jobs of a sweep,
whose K and precision are mostly the same.
"""

from __future__ import annotations

from lcbench.config import Config
from lcbench.names import LEARNING_METHODS

DECISIONS_PER_M = 0.051
ACTING_MS = 0.5  # acting and bookkeeping per agent-decision
SIMULATION_MS = {"fast": 0.5, "sumo": 3.0, "highway_env": 20.0}  # by traffic core
STEP_MS = {"paper": (0.70, 0.244), "keras_as_run": (4.2, 3.2)}  # a + b x transitions, per step


def decision_ms(cfg: Config) -> float:
    """One agent's CPU ms per decision when it only acts (a test lap)."""
    return ACTING_MS + SIMULATION_MS[cfg.env.traffic_core]


def update_ms(cfg: Config) -> float:
    """One agent's CPU ms of gradient steps per decision."""
    agent = cfg.agent
    steps = agent.updates_per_decision
    batch = agent.update_batch or agent.batch_size // steps
    fixed, per_transition = STEP_MS[agent.network]
    return steps * (fixed + per_transition * batch)


def expected_cpu_s(cfg: Config) -> float:
    """CPU seconds of the job `cfg` describes: every agent it trains (its seeds times its
    pooled configurations) for `train.episodes` laps and tests for `test.episodes`, or, for a
    method that does not learn, only the tests."""
    agents = max(len(cfg.seeds), 1) * (1 + len(cfg.pool))
    decisions = DECISIONS_PER_M * cfg.env.lap_length_m
    acting = decision_ms(cfg)
    if cfg.method.name not in LEARNING_METHODS:
        return agents * cfg.test.episodes * decisions * acting / 1e3
    tests = cfg.test.episodes if cfg.train.test_after else 0
    ms = cfg.train.episodes * decisions * (acting + update_ms(cfg)) + tests * decisions * acting
    return agents * ms / 1e3
