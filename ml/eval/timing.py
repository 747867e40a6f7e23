"""One timer for every ms-per-frame the project reports: the median of repeated warm calls, in this process."""

from __future__ import annotations

import statistics
import time


def median_ms(function, repeats: int, warmup: int = 2, slow_call_s: float | None = None,
              slow_repeats: int = 2) -> float:
    """Median wall time of ``function()`` in ms over ``repeats`` calls after ``warmup`` calls.

    With ``slow_call_s``, a first warm-up call slower than that ends the warm-up and the median is
    taken over ``slow_repeats`` calls (benchmarks of paths that take seconds per frame).
    """
    for index in range(max(warmup, 1 if slow_call_s is not None else 0)):
        start = time.perf_counter()
        function()
        if index == 0 and slow_call_s is not None and time.perf_counter() - start > slow_call_s:
            repeats = min(repeats, slow_repeats)
            break
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        samples.append((time.perf_counter() - start) * 1000.0)
    return float(statistics.median(samples))


def alternating_median_ms(calls, repeats: int, warmup: int = 2) -> list[float]:
    """Median wall time in ms of each of ``calls``, run in turn repeat by repeat after ``warmup`` rounds,
    so that a busy moment of a shared machine slows all of them rather than one."""
    for _ in range(warmup):
        for call in calls:
            call()
    samples = [[] for _ in calls]
    for _ in range(repeats):
        for call, spent in zip(calls, samples):
            start = time.perf_counter()
            call()
            spent.append((time.perf_counter() - start) * 1000.0)
    return [float(statistics.median(spent)) for spent in samples]
