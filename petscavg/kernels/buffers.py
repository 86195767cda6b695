"""Large transient arrays in memory of their own (anonymous mmap), returned to the system
when they are freed.

Debian's PETSc loads a library (SuperLU_DIST) that turns off glibc's mmap of large blocks
when the process starts, so a large numpy array freed in the middle of the heap stays
there: the next large array fits in the hole only if it is not larger, and the heap grows
by the difference otherwise.  The stencils of the renewals and of the v-step (27 doubles per
node, 230 MB per rank at 129^3 on 2 ranks) are made and freed many times in a run, in
different sizes, and each such growth stays to the end (5 kidneys at 129^3: +174 MB at the
second v-step alone).  The arrays from :func:`zeros` and :func:`empty` at or above
``THRESHOLD`` bytes are mapped for themselves and unmapped when the last view of them is
freed; smaller ones (the per-evaluation arrays, reused from the heap without faulting pages
in again) are numpy's own.
"""

from __future__ import annotations

import mmap

import numpy as np

THRESHOLD = 16 << 20  # bytes


def empty(shape, dtype=float) -> np.ndarray:
    """An uninitialised array (of zeros when mapped); mapped at or above THRESHOLD bytes."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape, dtype=np.int64))
    size = count * dtype.itemsize
    if size < THRESHOLD:
        return np.empty(shape, dtype=dtype)
    return np.frombuffer(mmap.mmap(-1, size), dtype=dtype, count=count).reshape(shape)


def zeros(shape, dtype=float) -> np.ndarray:
    """An array of zeros; mapped at or above THRESHOLD bytes (anonymous maps are zero)."""
    dtype = np.dtype(dtype)
    if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize < THRESHOLD:
        return np.zeros(shape, dtype=dtype)
    return empty(shape, dtype)
