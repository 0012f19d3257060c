"""Fewer torch threads while other processes compete for a CPU worker's cores.

torch's CPU kernels run on an OpenMP team whose threads spin at every barrier. When the team has a
thread for every core and another CPU-heavy process runs beside it, a descheduled team member stalls
the others: measured on the project's 2-core AMD EPYC (docs/performance.md), the reference frame's
refinement took 0.28 s p50 alone with 2 threads, and 0.56 s p50 / 1.6 s max (single backbone calls of
1.2–1.4 s instead of 0.1 s) with one busy process beside it; with 1 thread beside that process it took
0.35 s p50 / 0.38 s max. A 10× slower network call is more than any deadline estimate can absorb.

So the worker watches its own requests: a request that used much less CPU than its threads could
have (``cpu_s / (wall_s × threads)`` under ``low``: 0.91–0.93 alone, 0.53–0.70 beside one busy process,
same machine) ran on shared cores, and the next ones run with one
thread; after ``probe_after_s`` the full team is tried again (one request: if the cores are still
shared, back to one thread). Own processes only: it reads the worker's CPU time, never the machine's
load, so it behaves the same in a container.
"""

from __future__ import annotations

import time
from typing import Callable, Optional


class ThreadGovernor:
    """``set_threads(n)`` applies a thread count (``torch.set_num_threads``); ``observe`` each request."""

    def __init__(self, max_threads: int, set_threads: Callable[[int], None], *, low: float = 0.8,
                 probe_after_s: float = 30.0, min_wall_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic):
        if max_threads < 1:
            raise ValueError(f"max_threads must be at least 1, got {max_threads}")
        self.max_threads = max_threads
        self.threads = max_threads
        self.low = low
        self.probe_after_s = probe_after_s
        self.min_wall_s = min_wall_s
        self._set = set_threads
        self._clock = clock
        self._reduced_at: Optional[float] = None
        self.reductions = 0  # how often it went down to one thread

    @property
    def active(self) -> bool:
        return self.max_threads > 1

    def observe(self, wall_s: float, cpu_s: float) -> Optional[int]:
        """One request took ``wall_s`` and the process used ``cpu_s`` of CPU meanwhile; returns the new
        thread count when it changes (None otherwise)."""
        if not self.active or wall_s < self.min_wall_s:
            return None
        now = self._clock()
        if self.threads > 1:
            if cpu_s / (wall_s * self.threads) < self.low:
                self._reduced_at = now
                self.reductions += 1
                return self._apply(1)
            return None
        if self._reduced_at is not None and now - self._reduced_at >= self.probe_after_s:
            return self._apply(self.max_threads)  # probe: the next request shows whether the cores are free
        return None

    def _apply(self, n: int) -> int:
        self.threads = n
        self._set(n)
        return n
