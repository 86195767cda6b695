"""Output: HDF5 + XDMF 3 that ParaView opens, and summary.json.  The layout is a contract
(README.md, "Output"):

* datasets in natural C order, (ny, nx) or (nz, ny, nx), vector components last in x, y, z
  order (in 2D vectors have 3 components with z = 0, so that ParaView shows them as vectors);
* node data: ``V``, ``average_mask`` (mean of the deformed masks: the average object), and per
  shape i: ``input_i`` (v_i), ``mask_i`` (chi_i), ``displacement_i`` (Phi_i - x in units of
  Omega), ``deformed_mask_i`` (chi_i o Phi_i^-1);
* cell data (one value per grid cell, at the cell centre), per shape: ``det_i``, ``length_i``
  (|D Phi_i|_2), ``area_i`` (|cof D Phi_i|_2, 3D only), ``energy_density_i`` (the weighted W);
* root attributes: dimension, level, nodes, origin, spacing (x, y, z order), the parameters.

Written in parallel with h5py's MPI driver (an h5py without it serves one rank): each rank
writes its own block, so the files do not depend on the number of ranks.  Files are written
under a temporary name and renamed when complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import re

import h5py
import numpy as np
from petsc4py import PETSc

from ..errors import UserError
from ..grid.level import Level
from ..model.diagnostics import LevelFields
from .atomic import PARTIAL_PREFIX, partial_name, write_text


def check_parallel_hdf5(ranks: int) -> None:
    """UserError unless h5py can write from ``ranks`` ranks (its MPI driver, or one rank).
    Not collective: every rank decides the same."""
    if ranks > 1 and not h5py.get_config().mpi:
        raise UserError(f"this h5py was built without MPI, so {ranks} ranks cannot write the "
                        "output: install parallel h5py (Debian: python3-h5py-mpi, as "
                        "scripts/setup does) or run on one rank")


def open_h5(path: str, mode: str, comm) -> h5py.File:
    """``path`` opened by every rank of ``comm`` (an mpi4py communicator): with h5py's MPI
    driver, or on one rank without it.  Collective."""
    check_parallel_hdf5(comm.size)
    if h5py.get_config().mpi:
        return h5py.File(path, mode, driver="mpio", comm=comm)
    return h5py.File(path, mode)


def _collective(dset):
    """Collective writes into ``dset`` (with h5py's MPI driver; a no-op without it)."""
    return dset.collective if h5py.get_config().mpi else contextlib.nullcontext()


class LevelWriter:
    """Writes one level's fields to ``<stem>.h5`` and ``<stem>.xdmf``.  Collective."""

    def __init__(self, level: Level, path_stem: str, attributes: dict):
        self.level = level
        self.stem = path_stem
        self.h5_path = path_stem + ".h5"
        self.tmp_path = partial_name(self.h5_path)
        comm = level.comm.tompi4py()
        self.comm = comm
        self.file = open_h5(self.tmp_path, "w", comm)
        for key, value in attributes.items():
            self.file.attrs[key] = value
        self.node_fields: list[tuple[str, int]] = []
        self.cell_fields: list[str] = []

    def _node_slab(self):
        lev = self.level
        return tuple(slice(s, e) for s, e in reversed(lev.ranges))

    def node_field(self, name: str, vec: PETSc.Vec, dof: int = 1) -> None:
        lev = self.level
        n = lev.n
        arr = vec.getArray(readonly=True).reshape(tuple(reversed(lev.owned_shape)) + (dof,))
        comps = 3 if (dof > 1 and lev.dim == 2) else dof
        shape = (n,) * lev.dim + ((comps,) if dof > 1 else ())
        dset = self.file.create_dataset(name, shape=shape, dtype="f8")
        if dof > 1 and comps != dof:
            arr = np.concatenate([arr, np.zeros(arr.shape[:-1] + (comps - dof,))], axis=-1)
        data = arr if dof > 1 else arr[..., 0]
        with _collective(dset):
            dset[self._node_slab()] = data
        self.node_fields.append((name, comps if dof > 1 else 1))

    def cell_field(self, name: str, values: np.ndarray) -> None:
        lev = self.level
        shape = (lev.n - 1,) * lev.dim
        dset = self.file.create_dataset(name, shape=shape, dtype="f8")
        lo = [s for s, _ in lev.ranges]
        slab = tuple(slice(lo[k], lo[k] + lev.cell_shape[k]) for k in reversed(range(lev.dim)))
        with _collective(dset):
            dset[slab] = values.reshape(tuple(reversed(lev.cell_shape)))
        self.cell_fields.append(name)

    def close(self, xdmf: bool = True) -> None:
        """Close, rename to the final name and (``xdmf``) write the XDMF (rank 0)."""
        self.file.close()
        self.comm.Barrier()
        if self.comm.rank == 0:
            os.replace(self.tmp_path, self.h5_path)
            if xdmf:
                write_text(self.stem + ".xdmf", self.xdmf())
        self.comm.Barrier()

    def xdmf(self) -> str:
        """XDMF 3 text: a 3DCoRectMesh (2D grids as 1 x ny x nx), z, y, x order throughout."""
        return xdmf_document([self.grid_xml()])

    def grid_xml(self, time: float | None = None, h5_ref: str | None = None) -> str:
        """The <Grid> element of this level's fields (``h5_ref``: the HDF5 file's path as
        the XDMF file refers to it; default its base name)."""
        lev = self.level
        n, h = lev.n, lev.h
        nodes = [n] * lev.dim + [1] * (3 - lev.dim)  # x, y, z
        cells = [n - 1] * lev.dim + [1] * (3 - lev.dim)
        ndims = " ".join(map(str, reversed(nodes)))
        cdims = " ".join(map(str, reversed(cells)))
        h5 = h5_ref or os.path.basename(self.h5_path)
        out = [
            f'    <Grid Name="level{lev.level}" GridType="Uniform">',
        ]
        if time is not None:
            out.append(f'      <Time Value="{time:g}"/>')
        out += [
            f'      <Topology TopologyType="3DCoRectMesh" Dimensions="{ndims}"/>',
            '      <Geometry GeometryType="ORIGIN_DXDYDZ">',
            '        <DataItem Dimensions="3" NumberType="Float" Precision="8" '
            'Format="XML">0 0 0</DataItem>',
            '        <DataItem Dimensions="3" NumberType="Float" Precision="8" '
            f'Format="XML">{h!r} {h!r} {h!r}</DataItem>',
            "      </Geometry>",
        ]
        for name, comps in self.node_fields:
            kind = "Vector" if comps > 1 else "Scalar"
            dims = ndims + (f" {comps}" if comps > 1 else "")
            out += [
                f'      <Attribute Name="{name}" AttributeType="{kind}" Center="Node">',
                f'        <DataItem Dimensions="{dims}" NumberType="Float" Precision="8" '
                f'Format="HDF">{h5}:/{name}</DataItem>',
                "      </Attribute>",
            ]
        for name in self.cell_fields:
            out += [
                f'      <Attribute Name="{name}" AttributeType="Scalar" Center="Cell">',
                f'        <DataItem Dimensions="{cdims}" NumberType="Float" Precision="8" '
                f'Format="HDF">{h5}:/{name}</DataItem>',
                "      </Attribute>",
            ]
        out.append("    </Grid>")
        return "\n".join(out)




def xdmf_document(grids: list[str], temporal: bool = False) -> str:
    """An XDMF 3 document holding the given <Grid> elements (a time series if temporal)."""
    head = ['<?xml version="1.0" ?>',
            '<Xdmf Version="3.0" xmlns:xi="http://www.w3.org/2001/XInclude">', "  <Domain>"]
    if temporal:
        head.append('    <Grid Name="series" GridType="Collection" CollectionType="Temporal">')
        tail = ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
    else:
        tail = ["  </Domain>", "</Xdmf>", ""]
    return "\n".join(head + grids + tail)


def write_level(path_stem: str, fields: LevelFields, params,
                extra_attrs: dict | None = None) -> LevelWriter:
    """All fields of one level; returns the (closed) writer.  Collective."""
    level = fields.level
    attrs = {
        "dimension": level.dim,
        "level": level.level,
        "nodes": level.n,
        "origin": np.zeros(level.dim),
        "spacing": np.full(level.dim, level.h),
        "eps": params.eps_factor * level.h,
        "n_shapes": len(fields.inputs),
        "parameters": json.dumps({k: v for k, v in params.as_dict().items()}, default=str),
    }
    for key, value in params.as_dict().items():
        if isinstance(value, (int, float, str, bool)):
            attrs["param_" + key] = value
    attrs.update(extra_attrs or {})
    writer = LevelWriter(level, path_stem, attrs)
    writer.node_field("V", fields.V)
    for i, (v, chi, u) in enumerate(zip(fields.inputs, fields.masks, fields.displacements)):
        writer.node_field(f"input_{i}", v)
        writer.node_field(f"mask_{i}", chi)
        writer.node_field(f"displacement_{i}", u, dof=level.dim)
    for i, p in enumerate(fields.deformed):
        writer.node_field(f"deformed_mask_{i}", p)
    writer.node_field("average_mask", fields.average)
    for i, cells in enumerate(fields.cells):
        for name in ("det", "length", "area", "energy_density"):
            if name in cells:
                writer.cell_field(f"{name}_{i}", cells[name])
    writer.close()
    return writer


class TimeSeries:
    """``monitor.xdmf``: a temporal collection of snapshots (``-monitor_output N``) that
    ParaView plays; snapshot k is ``monitor/step_<k>.h5``.  Collective."""

    def __init__(self, outdir: str, comm):
        self.outdir = outdir
        self.comm = comm
        self.grids: list[str] = []
        if comm.rank == 0:
            os.makedirs(os.path.join(outdir, "monitor"), exist_ok=True)
        comm.Barrier()

    def add(self, fields: LevelFields, params, attrs) -> None:
        k = len(self.grids)
        stem = os.path.join(self.outdir, "monitor", f"step_{k:04d}")
        attrs = dict(attrs or {}, step=k)
        writer = write_level(stem, fields, params, attrs)
        self.grids.append(writer.grid_xml(time=k, h5_ref=f"monitor/step_{k:04d}.h5"))
        if self.comm.rank == 0:
            write_text(os.path.join(self.outdir, "monitor.xdmf"),
                       xdmf_document(self.grids, temporal=True))
        self.comm.Barrier()


def write_summary(path: str, summary: dict, comm) -> None:
    """summary.json on rank 0 (written under a temporary name, then renamed)."""
    if comm.rank == 0:
        write_text(path, json.dumps(summary, indent=1, default=float))
    comm.Barrier()


# ---------------------------------------------------------------------------------------------
# The output folder: created and checked before a run, never holding another run's files

# every file a run writes in its output folder (this module, post/), as patterns of names
RUN_FILES = re.compile(r"""^(?:summary\.json|checkpoint\.json|checkpoint_fields\.h5
    |petscavg\.log|monitor\.xdmf
    |average(?:_level\d+)?\.(?:h5|xdmf)
    |(?:inputs|deformations)(?:_\d+)?\.png|(?:average|energy|surfaces)\.png|surfaces\.json
    |average_surface\.(?:stl|ply|vtu)|input_\d+_surface\.vtu|input_frame_\d+\.h5
    |average_mask(?:_prob)?\.nii\.gz|deformed_mask_\d+\.nii\.gz
    |""" + re.escape(PARTIAL_PREFIX) + r""".+)$""", re.VERBOSE)
# the files of -monitor_output, in their subfolder
MONITOR_FILES = re.compile(r"^(?:step_\d+\.h5|" + re.escape(PARTIAL_PREFIX) + r".+)$")
# left by a run that failed before it wrote any result
LEFTOVERS = re.compile(r"^(?:petscavg\.log|" + re.escape(PARTIAL_PREFIX) + r".+)$")


def make_outdir(outdir: str) -> None:
    """Create the output folder (and its parents); OSError if impossible.  Not collective."""
    if os.path.lexists(outdir) and not os.path.isdir(outdir):
        raise NotADirectoryError(f"-outdir {outdir}: exists and is not a folder")
    os.makedirs(outdir, exist_ok=True)


def probe_outdir(outdir: str, rank: int) -> None:
    """Write, read back and remove a small file in the output folder; OSError if this rank
    cannot.  Not collective."""
    probe = os.path.join(outdir, f"{PARTIAL_PREFIX}probe-{rank}-{os.getpid()}")
    try:
        with open(probe, "w", encoding="ascii") as f:
            f.write("petscavg\n")
        with open(probe, encoding="ascii") as f:
            if f.read() != "petscavg\n":
                raise OSError(f"{outdir}: a written file reads back differently")
    finally:
        if os.path.lexists(probe):
            os.remove(probe)


def run_files(outdir: str) -> list[str]:
    """The files of an earlier run in the output folder (relative paths, sorted); other
    files are not the run's and are left alone.  Not collective."""
    found = []
    for name in sorted(os.listdir(outdir)):
        path = os.path.join(outdir, name)
        if name == "monitor" and os.path.isdir(path):
            found += [f"monitor/{n}" for n in sorted(os.listdir(path)) if MONITOR_FILES.match(n)]
        elif RUN_FILES.match(name) and not os.path.isdir(path):
            found.append(name)
    return found


def only_leftovers(files: list[str]) -> bool:
    """Whether ``files`` (of :func:`run_files`) are only what a run that failed before writing
    any result leaves (its log, unfinished temporary files)."""
    return all(LEFTOVERS.match(os.path.basename(f)) for f in files)


def describe_run(outdir: str, files: list[str]) -> str:
    """A few words on the earlier run whose ``files`` are in the folder."""
    try:
        with open(os.path.join(outdir, "summary.json"), encoding="utf-8") as f:
            summary = json.load(f)
        state = "complete" if summary.get("complete") else "incomplete"
        return (f"the files of a{'n' if state == 'incomplete' else ''} {state} run of case "
                f"'{summary.get('case', '?')}', level {summary.get('parameters', {}).get('level', '?')}")
    except (OSError, ValueError, AttributeError):
        shown = ", ".join(files[:3]) + (", ..." if len(files) > 3 else "")
        return f"the files of an earlier run ({shown})"


def remove_run_files(outdir: str, files: list[str]) -> None:
    """Remove an earlier run's ``files`` (and the monitor folder once empty).  Not collective."""
    for name in files:
        os.remove(os.path.join(outdir, name))
    monitor = os.path.join(outdir, "monitor")
    if any(f.startswith("monitor/") for f in files) and not os.listdir(monitor):
        os.rmdir(monitor)
