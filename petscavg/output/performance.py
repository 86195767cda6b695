"""Hardware figures to judge the kernels against: a STREAM-like triad and the peak memory."""

from __future__ import annotations

import resource
import time

import numpy as np


def triad_bandwidth(n: int = 1 << 24, repeats: int = 5, chunk: int = 1 << 15) -> float:
    """Best memory bandwidth (GB/s) of the STREAM triad a = b + s c over arrays of n doubles
    (numpy, one core), counting 24 bytes per element as STREAM does.

    The product s c goes through a cache-sized temporary, so the arrays in memory are read
    and written once each, as in STREAM.  Not collective.
    """
    b = np.random.default_rng(0).random(n)
    c = np.random.default_rng(1).random(n)
    a = np.empty(n)
    tmp = np.empty(chunk)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for lo in range(0, n, chunk):
            hi = min(lo + chunk, n)
            t = tmp[: hi - lo]
            np.multiply(c[lo:hi], 3.0, out=t)
            np.add(b[lo:hi], t, out=a[lo:hi])
        best = min(best, time.perf_counter() - t0)
    return 24.0 * n / best / 1e9


def peak_memory_mb() -> float:
    """Peak resident memory of this process (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
