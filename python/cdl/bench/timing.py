"""The benchmarks' timers: best-of-N wall time, and wall with CPU time (all threads of the
process; on a shared machine the CPU time shows the cost of the work itself)."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["best_time", "best_times", "rate"]


def best_times(fn: Callable[[], object], repeats: int = 5) -> tuple[float, float]:
    """Best wall time and best process CPU time of ``repeats`` calls of ``fn``, in seconds,
    after one warm-up call."""
    fn()
    wall = cpu = float("inf")
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - start)
        cpu = min(cpu, time.process_time() - start_cpu)
    return wall, cpu


def best_time(fn: Callable[[], object], repeats: int = 5) -> float:
    """Best wall time of ``repeats`` calls of ``fn`` in seconds (after one warm-up call)."""
    return best_times(fn, repeats)[0]


def rate(count: int, fn: Callable[[], object]) -> tuple[float, float]:
    """``fn()`` once: ``count`` per wall second and per CPU second of the process."""
    start, cpu = time.perf_counter(), time.process_time()
    fn()
    return count / (time.perf_counter() - start), count / (time.process_time() - cpu)
