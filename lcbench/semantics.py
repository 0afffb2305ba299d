"""Semantics versions: what a run computes, by part. Each is part of every config hash.

Bump `ENV` with any change to lcbench/env or lcbench/safety that alters a trajectory, a reward,
an `info` value or a filter verdict; bump `LEARNER` with any change to lcbench/agents that alters
an update, an exploration draw, what the memories hold or a test lap of a learned policy. A run
computed under other versions then has another hash: it is never reused or resumed.
tests/test_semantics.py holds the digests of a fixed lap and a fixed training run next to these
versions, so a change of behaviour without a bump fails, and a bump shows in review.
"""

import functools
import platform

ENV = 4  # 3: joint laps resolve crashes by uid; 4: info and metrics of the sensed cars
LEARNER = 4  # 4: a round's targets from one pass of the target network


@functools.cache
def cpu_kind() -> str:
    """The CPU's vendor and the instruction set torch's kernels use, e.g. "GenuineIntel AVX512".

    A run's bits depend on it besides the versions above: torch's CPU kernels (MKL's among
    them) take other code paths on other CPUs and may round differently (the learner's golden
    digest of tests/test_semantics.py differs between an Intel Xeon and an AMD EPYC, the
    environment's does not), so the same config and seed give the same run on the same kind
    of CPU, and a statistically equivalent but not bitwise equal one on another. Runs record
    it (tag lcbench.cpu); it is not part of the config hash."""
    import torch  # here: the versions above are read where torch is not needed

    vendor = platform.processor() or platform.machine() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    vendor = line.split(":", 1)[1].strip()
                    break
    except OSError:  # not Linux
        pass
    return f"{vendor} {torch.backends.cpu.get_cpu_capability()}"
