"""The memory a run will need, known before it is used.

The peak resident memory of one rank is estimated as

    M = B + N (a_d + b_d n) / p + N r_d n

with N = (2^L + 1)^d the nodes of the finest level, n the number of shapes, p the number of
ranks: B is what Python, PETSc, MPI, numba and the libraries take before the grids exist;
a_d + b_d n bytes per node are distributed over the ranks (the vectors and matrices of every
level, the TAO and multigrid work vectors, the per-shape fields); r_d n bytes per node do not
shrink with the ranks in the fit (the inputs do: rank 0 reads them and every rank keeps only
the block of each signed distance its nodes need; each shape's gathered box of V for the
composition is one candidate for what remains).

The 3D constants were fitted again (least squares, then rounded up) once the V-cycles kept
no intermediate data of PETSc's parallel triple products (``solvers/riesz.py``,
``galerkin_levels``): until then about 480 bytes per node and V-cycle on 2 ranks, against
80 on 1, had looked like a part that does not shrink with the ranks (r was 640).  KiTS19
left kidneys (``scripts/bench``'s) with ``-max_it 3`` on one level, the peak MiB per rank
(largest rank, the run's own ``peak_memory_mb_per_rank``): at 65^3 with 1, 3 and 5 shapes
on 1 rank 1012, 1549, 2088, on 2 ranks 668, 952, 1239, with 3 on 4 ranks (2 cores) 629, at
33^3 with 5 on 1 rank 499, at 129^3 with 5 on 2 ranks 7864.  The fit gave a, b, r = 1970,
934, 89 (within 2.2 % of every point); rounded up to 2100, 1000, 100 the estimate lies 2-9
% above each.  (Before: a, b, r = 2000, 500, 640; before the LMVM and interpolation changes
of ``solvers/deformation.py`` and ``grid/level.py``: 2200, 900, 750, fitted on generated
cylinders.)  Since the scalar V-cycles' finest operators are rows (``grid/stencil.py``, 116
instead of about 330 bytes per node for R and each shape's model) and the phase-field system
shares the level's scratch matrix, b is 800 (a fit gave 2050, 750, with r = 100 kept; rounded
up, the estimate lies 2-11 % above each point): the same kidneys with ``-max_it 3`` on one
level, peak MiB of the largest rank, at 65^3 with 1, 3 and 5 shapes on 1 rank 953, 1384,
1809, with 1 and 5 on 2 ranks 635, 1089, at 33^3 with 5 on 1 rank 465, at 129^3 with 5 on 2
ranks 6767 (7864 before); three cylinders at 65^3 on 1 rank 1374.  The length matrix went
after these measurements (330 bytes per node less, shared): they are at least what the runs
take now.

The 2D constants are those of the earlier fit, an estimate above what the leaner kernels
need.  They were measured (peak RSS, ``/usr/bin/time -v``) on the generated bars with
Debian's PETSc 3.18 and ``-h0 elastic``, ``-max_it 3 -figures 0`` (more alternations do not
raise the peak): levels 7, 8 and 9 with 2 shapes, level 7 with 4 shapes, level 8 on 2 ranks
(MiB: 296, 482, 1193, 333 and 396 on 2 ranks), and B, a, b and r fitted to these (with the
3D points of that time) and rounded up, so that the estimate lies 5-20 % above what was
measured.

The tangent initial Hessian (``-h0 tangent``, the 2D default) adds t_d n bytes per node,
distributed: its coupled dof-d matrix and the metric it starts from, their multigrid levels
and the stencil of a renewal, per shape (2D: measured 860 MiB against 625 estimated without
it for five 257^2 shapes on 2 ranks, i.e. 1490 bytes per node and shape; t_2 = 1600; 3D:
``TANGENT_PER_NODE``).  The pictures and surfaces that the ranks draw afterwards and large
source images are not counted.

Not collective: pure Python (plus ``/proc`` and the cgroup files for what is available).
"""

from __future__ import annotations

import math
import os
from typing import Optional

import numpy as np

from .paths import (ARRAY_SUFFIXES, GIFTI_SUFFIXES, IMAGE_SUFFIXES, NIFTI_SUFFIXES, file_suffix,
                    split_dataset)

# surfaces (meshio reads more, which are 3D as well)
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".vtk", ".vtu", ".msh", ".mesh", ".inp")

# B (MB)
BASE_MB = 250.0
# bytes per node of the finest level: a_d, b_d (distributed), r_d (on every rank), per d,
# with the default descent (-descent lbfgs): b_d is the fit's (made with one TAO LMVM per
# shape, 720 and 800) less what the shared TAO saves (solvers/lbfgs.py): in 2D its 10
# vectors of 2 components, in 3D (with the histories in single precision) rounded down to
# 430 so that the estimate of 5 kidneys at 129^3 on 2 ranks (4503 MiB measured,
# LMVM_PER_NODE) lies within a quarter above it (5624)
PER_NODE = {2: (1800.0, 560.0, 650.0), 3: (2100.0, 430.0, 100.0)}
# what one TAO LMVM per shape (-descent lmvm) adds per node and shape: 3D measured on 5
# KiTS19 kidneys, 2 ranks, one level, -max_it 3 (6 with 65^3), peak MiB of the largest rank
# (the run's own), lmvm against lbfgs: 1045 against 883 at 65^3, 6407 against 4874 at 129^3,
# i.e. 244 and 300 bytes per node and shape (with a renewal's weights in place, riesz.py,
# lbfgs took 856 and 4864, and 821 and 4503 with its histories in single precision, the
# default: 372 bytes per node and shape against lmvm at 129^3); 2D: the 10 vectors of 2
# components
LMVM_PER_NODE = {2: 160.0, 3: 380.0}
# t_d: bytes per node and shape of the tangent model (3D: 2 KiTS19 kidneys on 2 ranks,
# -max_it 3 on one level, peak MiB of the largest rank with -h0 tangent against elastic:
# 505 against 328 at 33^3, 2301 against 811 at 65^3, i.e. 5.2 and 5.7 kB per node and shape)
TANGENT_PER_NODE = {2: 1600.0, 3: 6000.0}


def nodes(level: int, dim: int) -> int:
    """Nodes of the finest level."""
    return (2**level + 1) ** dim


def estimate_mb(level: int, dim: int, n_shapes: int, ranks: int,
                tangent: bool = False, descent: str = "lbfgs") -> float:
    """Estimated peak resident memory of one rank (MB); ``tangent``: with the tangent
    initial Hessian; ``descent``: -descent (lmvm holds a TAO LMVM per shape)."""
    a, b, r = PER_NODE[dim]
    if tangent:
        b += TANGENT_PER_NODE[dim]
    if descent == "lmvm":
        b += LMVM_PER_NODE[dim]
    n = nodes(level, dim)
    return BASE_MB + n * ((a + b * n_shapes) / max(ranks, 1) + r * n_shapes) / 2**20


def _read_number(path: str) -> Optional[int]:
    try:
        with open(path, encoding="ascii") as f:
            text = f.read().strip()
    except (OSError, UnicodeDecodeError):
        return None
    return int(text) if text.isdigit() else None


def _cgroup_available_bytes() -> Optional[int]:
    """What the memory cgroup of this process still allows (v2 or v1), None if unlimited."""
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit = _read_number(limit_file)
        if limit is None or limit >= 1 << 60:
            continue
        usage = _read_number(usage_file) or 0
        # the page cache counts in the usage but is given back under pressure
        stat = os.path.join(os.path.dirname(limit_file), "memory.stat")
        try:
            with open(stat, encoding="ascii") as f:
                fields = dict(line.split()[:2] for line in f if len(line.split()) >= 2)
            usage -= int(fields.get("inactive_file", fields.get("total_inactive_file", 0)))
        except (OSError, ValueError):
            pass
        return max(limit - max(usage, 0), 0)
    return None


def available_mb() -> Optional[float]:
    """Memory available for new processes on this machine (MB): MemAvailable of
    /proc/meminfo, or less if the cgroup of this process is limited.  None if unknown."""
    found = []
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    limited = _cgroup_available_bytes()
    if limited is not None:
        found.append(limited)
    return min(found) / 2**20 if found else None


def _array_ndim(path: str) -> Optional[int]:
    """Dimensions (without singleton axes) of the array of a .npy or HDF5 input, read from
    its header only; None when that fails (the reader reports the file)."""
    file, key = split_dataset(path)
    try:
        if file_suffix(file) == ".npy":
            shape = np.load(file, mmap_mode="r", allow_pickle=False).shape
        elif file_suffix(file) in (".h5", ".hdf5"):
            import h5py

            with h5py.File(file, "r", driver=None) as f:
                if key is None:
                    found: list = []
                    f.visititems(lambda name, obj: found.append(obj.shape)
                                 if isinstance(obj, h5py.Dataset) and not found else None)
                    shape = found[0]
                else:
                    shape = f[key].shape
        else:
            return None
    except Exception:  # noqa: BLE001 - any damage is the reader's to report
        return None
    return sum(1 for s in shape if s > 1)


def input_dimension(paths: list[str]) -> Optional[int]:
    """The largest dimension the input files will have, guessed from their suffixes (and
    array headers) without reading them; None if unknown (missing files, unknown suffixes:
    reading them will tell)."""
    dims = []
    for path in paths:
        file = split_dataset(path)[0]
        suffix = file_suffix(file)
        if not os.path.isfile(file):
            continue
        if suffix in IMAGE_SUFFIXES:
            dims.append(2)
        elif suffix in ARRAY_SUFFIXES:
            ndim = _array_ndim(path)
            if ndim in (2, 3):
                dims.append(ndim)
        elif suffix in NIFTI_SUFFIXES + GIFTI_SUFFIXES or suffix in MESH_SUFFIXES:
            dims.append(3)
    return max(dims) if dims else None


def describe(mb: float) -> str:
    """``812 MB`` or ``3.4 GB``."""
    return f"{mb / 1024:.1f} GB" if mb >= 1024 else f"{math.ceil(mb)} MB"
