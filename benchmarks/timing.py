"""What the timing benchmarks share: the best of a few runs of one call."""

from __future__ import annotations

import time


def best_of(repeat: int, f, *args):
    """Call ``f(*args)`` ``repeat`` times (at least once) -> (the fewest seconds of one
    call, the last call's result). The best run is the one least disturbed by whatever
    else the machine does."""
    times, out = [], None
    for _ in range(max(1, int(repeat))):
        t0 = time.perf_counter()
        out = f(*args)
        times.append(time.perf_counter() - t0)
    return min(times), out
