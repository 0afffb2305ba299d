"""Every reward variant of the study, in one place, as data.

The paper's reward per decision period is piecewise: a collision gives r_co; otherwise an
illegal lane change gives r_ch1, an invalid one r_ch2, a legal one r_v + r_ch3, and normal
driving r_v, with r_v = lambda * (v - v_ref). Variants change coefficients or add a chain
collision term; the terms are returned separately so they can be logged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace


@dataclass(frozen=True)
class RewardParams:
    r_co: float = -10.0
    r_ch1: float = -5.0
    r_ch2: float = -3.0
    r_ch3: float = -1.0
    lambda_v: float = 0.04
    v_ref_mph: float = 25.0
    r_chain: float = 0.0
    penalize_illegal: bool = True
    penalize_invalid: bool = True
    charge_vetoed_requests: bool = False
    """The original code charges r_ch3 also for a request the rule filter cancels."""


REWARD_VARIANTS: dict[str, RewardParams] = {
    "paper": RewardParams(),
    "original_code": RewardParams(r_co=-20.0, charge_vetoed_requests=True),
    "chain_collision": RewardParams(r_chain=-20.0),
    "no_lane_change_cost": RewardParams(r_ch3=0.0),
    "speed_only": RewardParams(r_ch3=0.0, penalize_illegal=False, penalize_invalid=False),
    "heavy_collision": RewardParams(r_co=-50.0),
}


INERT_WHILE_ZERO: dict[str, str] = {
    "r_co": "collisions",
    "r_ch1": "illegal_requests",
    "penalize_illegal": "illegal_requests",
    "r_chain": "chain_collisions",
    "charge_vetoed_requests": "rule_vetoes",
}
"""A coefficient or switch (key) that enters no period's reward while this per-episode count
(value, `lcbench.names.LAP_METRICS`) stays zero: `reward_terms` reads it only for a period
with a collision, an illegal request, a chain collision or a vetoed request."""


def differing_fields(a: RewardParams, b: RewardParams) -> list[str]:
    return [f.name for f in fields(RewardParams) if getattr(a, f.name) != getattr(b, f.name)]


def same_rewards(a: RewardParams, b: RewardParams, totals: dict[str, float]) -> bool:
    """Do `a` and `b` give every period the same reward, bit for bit, on laps whose episode
    counts summed to `totals`? Only if each field they differ in is inert while a count that
    stayed zero (`INERT_WHILE_ZERO`); a missing count is taken as nonzero."""
    return all(
        name in INERT_WHILE_ZERO and totals.get(INERT_WHILE_ZERO[name], 1) == 0
        for name in differing_fields(a, b)
    )


def reward_params(variant: str, overrides: dict | None = None) -> RewardParams:
    """The named variant with coefficients or switches overridden; ValueError (one line naming
    the key) for an unknown name or a value of the wrong kind (switches are booleans,
    coefficients finite numbers)."""
    if variant not in REWARD_VARIANTS:
        raise ValueError(
            f"reward: unknown variant {variant!r}; allowed: {', '.join(REWARD_VARIANTS)}"
        )
    overrides = dict(overrides or {})
    switches = {f.name for f in fields(RewardParams) if f.type in (bool, "bool")}
    known = {f.name for f in fields(RewardParams)}
    for key in sorted(overrides):
        value = overrides[key]
        if key not in known:
            raise ValueError(
                f"reward_overrides: unknown key {key!r}; allowed: {', '.join(sorted(known))}"
            )
        if key in switches:
            if not isinstance(value, bool):
                raise ValueError(f"reward_overrides.{key}={value!r}: expected true or false")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"reward_overrides.{key}={value!r}: expected a number")
        elif not math.isfinite(value) or abs(value) > 1e6:
            raise ValueError(f"reward_overrides.{key}={value!r}: must be finite, |x| <= 1e6")
    return replace(REWARD_VARIANTS[variant], **overrides)


@dataclass(frozen=True)
class DecisionOutcome:
    """What happened in one decision period, as far as the reward is concerned."""

    speed_mph: float
    collisions: int = 0
    chain_collisions: int = 0
    illegal: bool = False
    invalid: bool = False
    requested: bool = False
    executed: bool = False
    vetoed: bool = False


def reward_terms(params: RewardParams, outcome: DecisionOutcome) -> dict[str, float]:
    """The reward of one decision period, split into named terms that sum to it."""
    terms = {"collision": 0.0, "illegal": 0.0, "invalid": 0.0, "lane_change": 0.0, "speed": 0.0}
    if outcome.collisions > 0:
        terms["collision"] = params.r_co
    elif outcome.illegal and params.penalize_illegal:
        terms["illegal"] = params.r_ch1
    elif outcome.invalid and params.penalize_invalid:
        terms["invalid"] = params.r_ch2
    else:
        terms["speed"] = params.lambda_v * (outcome.speed_mph - params.v_ref_mph)
        charged = outcome.executed or (outcome.vetoed and params.charge_vetoed_requests)
        if outcome.requested and not outcome.illegal and charged:
            terms["lane_change"] = params.r_ch3
    terms["chain"] = params.r_chain * outcome.chain_collisions
    return terms
