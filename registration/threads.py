"""The registration's thread pools, in one place: per-item maps and the one background job.

Open3D and OpenCV release the GIL in their heavy calls, so threads (not processes) share the
views' clouds and features without copying them. ``workers`` (RegistrationSettings.workers, 2 by
default: the machines this runs on have 2 cores) is the only knob.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any


def parallel_map(fn: Callable, items: Sequence, workers: int) -> list:
    """``[fn(x) for x in items]``, on ``workers`` threads when more than one, results in the order of ``items``."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))


def parallel_map_two(first: Callable, second: Callable, items: Sequence,
                     workers: int) -> tuple[list, float, list]:
    """``first`` and ``second`` of every item on one pool (the second of a view runs beside the first of others).

    Returns the results of ``first``, the seconds until the last of them was done, and those of ``second``.
    """
    t = time.perf_counter()
    if workers <= 1 or len(items) <= 1:
        a = [first(x) for x in items]
        seconds = time.perf_counter() - t
        return a, seconds, [second(x) for x in items]
    with ThreadPoolExecutor(workers) as pool:
        jobs = [(pool.submit(first, x), pool.submit(second, x)) for x in items]
        a = [f.result() for f, _ in jobs]
        seconds = time.perf_counter() - t
        return a, seconds, [s.result() for _, s in jobs]


def timed(fn: Callable, *args: Any) -> tuple[Any, float]:
    """``(fn(*args), seconds it took)``."""
    t = time.perf_counter()
    return fn(*args), time.perf_counter() - t


def in_background(fn: Callable, *args: Any) -> Future:
    """``fn(*args)`` started on a thread of its own; the future's result is ``(fn(*args), seconds it took)``."""
    pool = ThreadPoolExecutor(1)
    job = pool.submit(timed, fn, *args)
    pool.shutdown(wait=False)
    return job
