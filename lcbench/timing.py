"""A small stopwatch: `with watch("update"):` adds the block's wall (and CPU) time to a part."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager


class Stopwatch:
    """Wall and process-CPU seconds per named part, summed over every `with watch(part):`."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self._open: dict[str, list[tuple[float, float]]] = defaultdict(list)

    @contextmanager
    def __call__(self, part: str) -> Iterator[None]:
        wall, cpu = time.perf_counter(), time.process_time()
        self._open[part].append((wall, cpu))
        try:
            yield
        finally:
            self._open[part].pop()
            self.wall[part] += time.perf_counter() - wall
            self.cpu[part] += time.process_time() - cpu

    def so_far(self) -> Stopwatch:
        """A copy with the blocks still running counted up to now (a checkpoint taken inside
        `with watch("total"):` records the time of the segment until then)."""
        now_wall, now_cpu = time.perf_counter(), time.process_time()
        copy = Stopwatch()
        copy.wall.update(self.wall)
        copy.cpu.update(self.cpu)
        for part, starts in self._open.items():
            for wall, cpu in starts:
                copy.wall[part] += now_wall - wall
                copy.cpu[part] += now_cpu - cpu
        return copy
