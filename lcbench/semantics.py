"""Semantics versions: what a run computes, by part. Each is part of every config hash.

Bump `ENV` with any change to lcbench/env or lcbench/safety that alters a trajectory, a reward,
an `info` value or a filter verdict; bump `LEARNER` with any change to lcbench/agents that alters
an update, an exploration draw, what the memories hold or a test lap of a learned policy. A run
computed under other versions then has another hash: it is never reused or resumed.
tests/test_semantics.py holds the digests of a fixed lap and a fixed training run next to these
versions, so a change of behaviour without a bump fails, and a bump shows in review.
"""

ENV = 4  # 3: joint laps resolve crashes by uid; 4: info and metrics of the sensed cars
LEARNER = 4  # 4: a round's targets from one pass of the target network
