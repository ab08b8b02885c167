"""Timing helpers shared by the suites: timed loops, percentiles and medians over repeats.

A benchmark is a function called many times. :func:`time_calls` times each call of one loop;
:func:`repeat_loops` runs several such loops and summarises each, so that the reports can give
the median of the per-loop figures (robust to another process stealing a core for a
second).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LoopStats:
    """One timed loop of calls.

    :param calls: how many calls were timed
    :param seconds: wall time of the whole loop
    :param p50: median time of one call, seconds
    :param p99: 99th percentile of one call, seconds
    """

    calls: int
    seconds: float
    p50: float
    p99: float


def time_calls(call: Callable[[int], object], calls: int) -> LoopStats:
    """Call ``call(i)`` for ``i`` in ``range(calls)`` and time every call.

    :param call: the benchmarked function; it gets the call number (to pick pre-drawn inputs)
    :param calls: number of calls
    :return: the loop's timings
    """
    durations = np.empty(calls, dtype=np.float64)
    clock = time.perf_counter
    start = clock()
    for i in range(calls):
        before = clock()
        call(i)
        durations[i] = clock() - before
    seconds = clock() - start
    return LoopStats(calls, seconds, float(np.percentile(durations, 50)), float(np.percentile(durations, 99)))


def calibrate(call: Callable[[int], object], target_seconds: float, min_calls: int = 20) -> int:
    """Warm ``call`` up and return how many calls take about ``target_seconds``.

    :param call: the benchmarked function (called with ``0, 1, ...`` during the warm-up)
    :param target_seconds: wanted duration of one timed loop
    :param min_calls: the fewest calls returned
    :return: calls per loop
    """
    warm = time_calls(call, min_calls)
    per_call = max(warm.seconds / warm.calls, 1e-7)
    return max(min_calls, int(target_seconds / per_call))


def repeat_loops(call: Callable[[int], object], calls: int, repeats: int) -> list[LoopStats]:
    """Run ``repeats`` timed loops of ``calls`` calls each.

    :return: one :class:`LoopStats` per loop
    """
    return [time_calls(call, calls) for _ in range(repeats)]


def median(values: Sequence[float]) -> float:
    """The median of ``values`` (a float, for JSON)."""
    return float(statistics.median(values))


def summarise(loops: Sequence[LoopStats], units_per_call: int) -> dict[str, float]:
    """Medians over loops of the per-call latency and of the throughput.

    :param loops: the timed loops
    :param units_per_call: work units per call (environment steps per step request)
    :return: ``{"p50_us", "p99_us", "steps_per_s", "repeats", "calls"}``: median over loops of
        each loop's p50 and p99 (microseconds) and of ``units_per_call * calls / seconds``
    """
    return {
        "p50_us": median([loop.p50 * 1e6 for loop in loops]),
        "p99_us": median([loop.p99 * 1e6 for loop in loops]),
        "steps_per_s": median([units_per_call * loop.calls / loop.seconds for loop in loops]),
        "repeats": len(loops),
        "calls": loops[0].calls,
    }
