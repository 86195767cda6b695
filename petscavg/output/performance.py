"""Hardware figures to judge the kernels against, measured in the run itself: a STREAM-like
triad, the peak floating-point rate of one core, the peak memory; the flop count of the
energy-and-gradient kernel and its place on the roofline."""

from __future__ import annotations

import math
import resource
import time

import numpy as np
from numba import njit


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


# ---------------------------------------------------------------------------------------------
# peak floating-point rate of one core

#: the instruction-set flags that decide the peak (x86: vector width and FMA)
SIMD_FLAGS = ("sse2", "avx", "fma", "avx2", "avx512f")


def cpu_simd_flags(path: str = "/proc/cpuinfo") -> list[str]:
    """Those of SIMD_FLAGS the first CPU of /proc/cpuinfo lists (empty if unreadable)."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    have = set(line.split(":", 1)[1].split())
                    return [name for name in SIMD_FLAGS if name in have]
    except OSError:
        pass
    return []


_FMA_ROWS = 4  # independent vector chains per loop iteration (the iterations too are)
_FMA_DEPTH = 8  # dependent FMAs per chain and iteration


@njit(cache=True, fastmath=True)
def _fma_chains(x, a, b, reps):
    """reps times: every x[k, j] <- x[k, j] a + b, 8 times over (fastmath: contracted to FMA,
    the loop over j vectorised).  4 rows of chains per iteration, and the iterations are
    independent of each other, so enough FMAs are in flight to cover their latency; x stays
    in L1 (one load and one store per 8 FMAs)."""
    m = x.shape[1]
    for _ in range(reps):
        for j in range(m):
            v0 = x[0, j]
            v1 = x[1, j]
            v2 = x[2, j]
            v3 = x[3, j]
            for _k in range(8):
                v0 = v0 * a + b
                v1 = v1 * a + b
                v2 = v2 * a + b
                v3 = v3 * a + b
            x[0, j] = v0
            x[1, j] = v1
            x[2, j] = v2
            x[3, j] = v3
    return x[0, 0]


def fma_peak(width: int = 128, flops: float = 2e9, repeats: int = 5) -> float:
    """Measured peak floating-point rate of one core (GFLOP/s, an FMA counting 2 flops):
    the best of ``repeats`` timings of independent FMA chains on a (4, width) float64 array
    (32 KB at most, in L1), about ``flops`` flops each, in the vector width LLVM chooses for
    this CPU (the one it chooses for the kernels).  Not collective.

    The kernels are compiled without contraction (every multiply and add an instruction of
    its own): on a core that issues multiplies and adds only on its FMA pipes they can reach
    half of this; on one with separate add pipes (AMD Zen) all of it."""
    x = np.ones((_FMA_ROWS, width))
    a, b = 1.0 - 1e-9, 1e-9  # the fixed point x = 1: the values stay normal
    _fma_chains(x, a, b, 1)  # compile (or load from the cache)
    per_rep = 2.0 * _FMA_ROWS * _FMA_DEPTH * width
    reps = max(1, int(flops / per_rep))
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _fma_chains(x, a, b, reps)
        best = min(best, time.perf_counter() - t0)
    return per_rep * reps / best / 1e9


# ---------------------------------------------------------------------------------------------
# flops of the energy-and-gradient kernel per Gauss point
#
# Counted from the source of ``kernels.assembly._shape_energy_{2,3}d`` with the branch-free
# density (``elasticity.density_stress_{2,3}d_simd``), plus ``kernels.corners.corner_volume``
# (timed with it), at the default material p = q = 4, r = s = 2 (in 3D a2 = 0: the variant
# without the area term) and the Q1 composition.  Every multiply, add, subtract and divide
# is 1 flop (there are no sqrt and no FMAs: the kernels are compiled without contraction);
# floor, min, max, compares, selects and sign changes are not flops.  A subexpression
# written twice counts once (LLVM eliminates it without fastmath: the same operation on the
# same operands), products of material constants are computed once per call, not per point.
# Per-cell work is divided by the 2^d points of the cell (a cell has as many corners).
#
# 3D (Q = 8 points and corners per cell), per point:
#   inputs         omega, va, vb from the nodal chi_i, v_i (``_omega_3d``, ``_v_values_3d``):
#                  two Q1 interpolations 2 x 8 x 2, (1 - v)^2 and v^2 times mis 5,
#                  omega 2                                                             39
#                  (counted for sums started from 0; ``_interp_3d`` starts them from the
#                  first product, 2 flops fewer: the totals below are 2 too high)
#   Phi            3 x (x0 + xq: 1, sum of 8 products: 16)                             51
#   D Phi          9 x (sum of 8 products: 16)                                        144
#   density and stress (``density_stress_3d_simd``)                                    94
#       cof F row 0 9, det 5, I1 = |F|^2 17, (I1 - 3)^2 and 2 (I1 - 3): 3,
#       volume term det^-2 + det^2 - 2 (times the constants) and its slope
#       2 (det - det^-3): 1/det, its square, 4 for the value, 3 for the slope = 9,
#       W = a1 w1 + a2 0 + a3 w3: 4, k1, k3: 2, P = k3 cof F + k1 F: 9 + 6 x 6 = 45
#   weights        w omega, times W and the 9 stresses                                 11
#   locate         Phi / h 3, local coordinates 3, box index (integers as doubles) 7   13
#   v o Phi and mismatch                                                               89
#       1 - xi 3; v o Phi: 4 pair products, 8 triple, 8 with v, 7 adds = 27;
#       grad (v o Phi): 16 + 16 + 12 (the last reuses the 4 pair products of v o Phi);
#       w (z^2 va + vb (1 - z)^2) 7, 2 w ((va + vb) z - vb) 5, times grad 3
#   sums of W and F                                                                     2
#   gradient accumulation (``_phase3_3d``): per (point, corner) 3 rows of 3 products,
#       2 adds, += (18) and 3 of 1 product, += (6): 8 x 24 = 192; onto the nodes 6      198
#   corner volume: 36 edge differences / h per cell (9 per point); per corner F + I 3,
#       cof F 27, det 5, Gamma and Gamma' 7, weight 1, sum 2 (45);
#       gradient: d Gamma / h 2, 9 x (product, +=, -=) 27 (29)                          83
#       (``_corner_volume_3d`` takes the differences of an edge and the products of its
#       two ends once per corner, twice per edge: not counted, like the selects)
#   --------------------------------------------------------------------------------------
#   with the gradient 724 = inputs 39 + Phi and D Phi 195 + density, stress and weights
#   105 + locate, v o Phi, mismatch and sums 104 + gradient accumulation 198 + corners 83;
#   the energy alone (want_grad false) 497: the same path without the gradient
#   accumulation (198) and the corners' gradient (29); it still computes the stress and the
#   mismatch's gradient factors (no separate energy-only density).
#   Divisions: 3 per point (1/det at the point, 1/det^2 and 1/det^2 / det per corner).
#
# 2D (Q = 4), per point: inputs 23 (2 x 4 x 2 + 5 + 2), Phi 18, D Phi 32, density and
# stress 43 (det 3, I1 7, power 3, volume 9, W 5, kf 3, k3 1, P 12; the power of q shares
# I1 - 2 and is dropped by the a2 = 0 select, 2 more if a2 != 0), weights 6, locate 8,
# v o Phi and mismatch 39 (1 - xi 2, v o Phi 11, grad 6 + 6, energies 7 + 5 + 2), sums 2,
# gradient accumulation 48 + 4 onto the nodes, corner volume 18 (edges 20 per cell, 13 per
# corner) + gradient 14: with the gradient 255, the energy alone 189.
#
# The counts are of the operations whose results are used: they are lower bounds of what the
# compiled code executes.  The branch-free powers (``_ipow_small``) also evaluate the
# alternatives of other exponents that the selects then drop (x^3, x^4 next to x^2): at most
# 8 more per point in 3D and 10 in 2D (about 1 % and 4 %).

KERNEL_FLOPS = {  # (dim, with the gradient): flops per Gauss point
    (3, True): 724, (3, False): 497,
    (2, True): 255, (2, False): 189,
}
#: what the counts assume of the material (p, q, r, s) and, in 3D, a2
COUNTED_EXPONENTS = (4.0, 4.0, 2.0, 2.0)


def kernel_flops_per_point(dim: int, params, gradient: bool = True) -> int | None:
    """Flops per Gauss point of one evaluation of the energy (and gradient) kernel as counted
    above, or None if the run's material or composition is not the one counted."""
    material = (params.p, params.q, params.r, params.s)
    if (tuple(map(float, material)) != COUNTED_EXPONENTS or params.composition != "q1"
            or (dim == 3 and params.a2 != 0.0) or (dim, gradient) not in KERNEL_FLOPS):
        return None
    return KERNEL_FLOPS[dim, gradient]


def mean_of(values) -> float | None:
    """Mean of the values that are not None (None if there are none)."""
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def roofline(flops: float, nbytes: float, seconds: float, peak_gflops: float,
             triad_gbs: float) -> dict:
    """The kernel's rates on one rank against that rank's measured limits: achieved GFLOP/s
    and GB/s, their fractions of the FMA peak and of the triad, and the bound that applies
    (the one with the larger fraction: arithmetic intensity flops / bytes above the machine
    balance peak / triad means flop-bound)."""
    seconds = max(seconds, 1e-30)
    gflops = flops / seconds / 1e9
    gbs = nbytes / seconds / 1e9
    f_peak = gflops / peak_gflops if peak_gflops > 0 else math.nan
    f_triad = gbs / triad_gbs if triad_gbs > 0 else math.nan
    return {"gflop_per_s": gflops, "fraction_of_peak": f_peak, "gb_per_s": gbs,
            "fraction_of_triad": f_triad,
            "bound": "flop" if not f_triad > f_peak else "memory",
            "fraction_of_bound": max(f_peak, f_triad)}
