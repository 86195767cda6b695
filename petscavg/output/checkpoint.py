"""Checkpoints, after every finished level and every ``-checkpoint_every`` alternations
within a level, and the exact restart from them (``-restart``).

A finished level leaves ``average_level<l>.h5`` with V and every displacement in float64
(bitwise the solver's state) and ``checkpoint.json`` (rank 0, atomic): the level, the
history and level summaries so far, and a fingerprint of everything the result depends on
(the parameters that change the fields and the input masks).  Each level starts from the
previous level's final fields alone (its solvers, quasi-Newton histories and step scales
are made afresh).

Within a level, every ``-checkpoint_every`` alternations the descent forgets its
quasi-Newton histories (in every run, interrupted or not) and ``checkpoint_fields.h5``
(V and the displacements, float64) and the ``mid`` entry of ``checkpoint.json`` (the
alternation, the step scales, the stopping test's memory) are written.  So the state there
is exactly what the checkpoint holds, and a run restarted from it ends with exactly the
fields and energies of an uninterrupted run; on another number of ranks, up to roundoff.
At most ``-checkpoint_every`` alternations of work are lost.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
from petsc4py import PETSc

from .atomic import write_text
from .fields import LevelWriter, open_h5

CHECKPOINT = "checkpoint.json"
# parameters that do not change the fields (where and how the results are shown)
NEUTRAL = {"outdir", "restart", "overwrite", "quiet", "figures", "memory_check", "bench",
           "monitor_output", "case"}


def fingerprint(params, shapes) -> str:
    """A hash of the parameters that change the result and of the input masks."""
    digest = hashlib.sha256()
    relevant = {k: v for k, v in params.as_dict().items() if k not in NEUTRAL}
    digest.update(json.dumps(relevant, sort_keys=True, default=str).encode())
    for s in shapes:
        digest.update(s.digest().encode())
    return digest.hexdigest()


def write(outdir: str, state: dict, comm) -> None:
    """checkpoint.json on rank 0.  Collective."""
    if comm.rank == 0:
        write_text(os.path.join(outdir, CHECKPOINT), json.dumps(state, default=float))
    comm.Barrier()


def read(outdir: str) -> dict | None:
    """The checkpoint of ``outdir`` (None if there is none).  Not collective."""
    path = os.path.join(outdir, CHECKPOINT)
    if not os.path.exists(path):
        return None
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def level_path(outdir: str, level: int) -> str:
    return os.path.join(outdir, f"average_level{level}.h5")


def mid_path(outdir: str) -> str:
    """The fields of the newest checkpoint within a level."""
    return os.path.join(outdir, "checkpoint_fields.h5")


def write_fields(path: str, level, V: PETSc.Vec, us: list, extra: dict | None = None) -> None:
    """V and the displacements (float64, each rank its owned block) into ``path``, with the
    scalar node fields ``extra`` (name: vector; the joint model's u_i, v_i, chi_i), written
    under a partial name and renamed once complete.  Collective."""
    writer = LevelWriter(level, path[:-len(".h5")], {})
    writer.node_field("V", V)
    for i, u in enumerate(us):
        writer.node_field(f"displacement_{i}", u, dof=level.dim)
    for name, vec in (extra or {}).items():
        writer.node_field(name, vec)
    writer.close(xdmf=False)


def load_named(path: str, level, targets: dict) -> None:
    """Scalar node fields of a checkpoint into the given vectors (name: vector), each rank
    reading its owned block.  Collective."""
    slab = tuple(slice(s, e) for s, e in reversed(level.ranges))
    with open_h5(path, "r", level.comm.tompi4py()) as f:
        for name, vec in targets.items():
            vec.setArray(np.ascontiguousarray(f[name][slab]).ravel())


def load_fields(path: str, level, n_shapes: int) -> tuple[PETSc.Vec, list]:
    """V and the displacements of a finished level, each rank reading its owned block.
    Collective."""
    slab = tuple(slice(s, e) for s, e in reversed(level.ranges))
    with open_h5(path, "r", level.comm.tompi4py()) as f:
        V = level.da.createGlobalVec()
        V.setArray(np.ascontiguousarray(f["V"][slab]).ravel())
        us = []
        for i in range(n_shapes):
            u = level.dav.createGlobalVec()
            u.setArray(np.ascontiguousarray(f[f"displacement_{i}"][slab][..., :level.dim]).ravel())
            us.append(u)
    return V, us
