"""Hardware figures to judge the kernels against: a STREAM-like triad and the peak memory."""

from __future__ import annotations

import resource
import time

import numpy as np


def triad_bandwidth(n: int = 20_000_000, repeats: int = 5) -> float:
    """Best memory bandwidth (GB/s) of a = b + s c over ``repeats`` trials (numpy, one core).

    Counts 3 arrays of n doubles moved per trial (read b, c; write a), as STREAM does.
    """
    b = np.random.default_rng(0).random(n)
    c = np.random.default_rng(1).random(n)
    a = np.empty(n)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.multiply(c, 3.0, out=a)
        np.add(a, b, out=a)
        best = min(best, time.perf_counter() - t0)
    # the two-pass numpy triad moves 5 arrays (c, a, a, b, a); report the traffic it really moved
    return 5 * 8 * n / best / 1e9


def peak_memory_mb() -> float:
    """Peak resident memory of this process (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
