"""Damaged inputs are refused with one line, never a traceback.

A small valid file of every supported format is written in tmp_path, then copies of it that
are truncated, bit-flipped or replaced by random bytes.  Every copy is read as the program
reads it (in-process, :func:`petscavg.cli.load_shapes`): either it still reads (a damaged file
may still be a valid image) or the error is one line naming the file.  The program itself runs
(a subprocess, as a user runs it) on the valid file and on a truncated copy of each format:
exit status 0, or exit status 2 with exactly one ``petscavg: error:`` line, and no traceback.
"""

from __future__ import annotations

import os

import meshio
import nibabel as nib
import numpy as np
import pytest
from PIL import Image

from problems import run_cli

from petscavg.cli import load_shapes
from petscavg.errors import UserError
from petscavg.options import Parameters

# the program on a small problem: inputs of 2D and 3D
RUN = ["-level", "4", "-coarse_level", "3", "-max_it", "2", "-figures", "0"]
RUN_3D = ["-level", "3", "-coarse_level", "3", "-max_it", "1", "-figures", "0"]


def _disc(n: int = 40) -> np.ndarray:
    rows, cols = np.indices((n, n))
    return ((cols - 18) ** 2 + (rows - 21) ** 2 <= 11**2).astype(np.uint8) * 255


def _ball(n: int = 14) -> np.ndarray:
    k, j, i = np.indices((n, n, n))
    return ((i - 6.5) ** 2 + (j - 7) ** 2 + (k - 6) ** 2 <= 4.5**2).astype(np.uint8)


def _octahedron() -> meshio.Mesh:
    """A closed, outward-oriented triangulated surface."""
    points = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                      dtype=float) * 5.0 + 1.0
    faces = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5],
             [0, 3, 5]]
    return meshio.Mesh(points, [("triangle", np.array(faces))])


def _write(path: str, kind: str) -> None:
    if kind in ("png", "tif", "pgm", "bmp", "gif"):
        Image.fromarray(_disc()).save(path)
    elif kind == "tif_float":
        Image.fromarray(_disc().astype(np.float32) / 255.0, mode="F").save(path)
    elif kind == "npy":
        np.save(path, _ball())
    elif kind == "npz":
        np.savez(path, shape=_ball())
    elif kind in ("nii", "nii.gz"):
        nib.save(nib.Nifti1Image(_ball(), np.diag([1.5, 1.5, 2.0, 1.0])), path)
    elif kind == "h5":
        import h5py

        with h5py.File(path, "w", driver=None) as f:
            f.create_dataset("labels", data=_ball())
    elif kind in ("stl_ascii", "stl_binary"):
        meshio.write(path, _octahedron(), file_format="stl", binary=kind == "stl_binary")
    elif kind in ("ply_ascii", "ply_binary"):
        meshio.write(path, _octahedron(), file_format="ply", binary=kind == "ply_binary")
    elif kind == "vtk":
        meshio.write(path, _octahedron(), file_format="vtk", binary=False)
    else:  # obj, off, vtu
        meshio.write(path, _octahedron())


# kind -> file suffix
FORMATS = {"png": ".png", "tif": ".tif", "tif_float": ".tif", "pgm": ".pgm", "bmp": ".bmp",
           "gif": ".gif", "npy": ".npy", "npz": ".npz", "nii": ".nii", "nii.gz": ".nii.gz",
           "h5": ".h5", "stl_ascii": ".stl", "stl_binary": ".stl", "obj": ".obj",
           "ply_ascii": ".ply", "ply_binary": ".ply", "off": ".off", "vtk": ".vtk",
           "vtu": ".vtu"}
TWO_D = ("png", "tif", "tif_float", "pgm", "bmp", "gif")


def _damaged(data: bytes, seed: int) -> dict:
    """Name -> damaged copy of ``data``: truncations, bit flips, random bytes."""
    rng = np.random.default_rng(seed)
    n = len(data)

    def flipped(count: int, lo: int, hi: int) -> bytes:
        out = bytearray(data)
        for pos in rng.integers(lo, max(hi, lo + 1), size=count):
            out[pos % n] ^= 1 << int(rng.integers(0, 8))
        return bytes(out)

    return {
        "half": data[: n // 2],
        "most": data[: max(1, n - 7)],
        "head": data[:16],
        "flip_head": flipped(3, 0, min(n, 64)),
        "flip_body": flipped(12, 0, n),
        "noise": rng.integers(0, 256, size=n, dtype=np.uint8).tobytes(),
    }


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict:
    """kind -> (valid file, {damage: damaged file})."""
    folder = tmp_path_factory.mktemp("fuzz")
    out = {}
    for seed, (kind, suffix) in enumerate(FORMATS.items()):
        valid = str(folder / f"{kind.replace('.', '_')}{suffix}")
        _write(valid, kind)
        with open(valid, "rb") as f:
            data = f.read()
        damaged = {}
        for name, blob in _damaged(data, seed).items():
            path = str(folder / f"{kind.replace('.', '_')}-{name}{suffix}")
            with open(path, "wb") as f:
                f.write(blob)
            damaged[name] = path
        out[kind] = (valid, damaged)
    return out


def read_as_the_program(path: str, dim: int):
    """load_shapes on the file (twice, as two inputs): the shapes or the UserError."""
    from petsc4py import PETSc

    level = 4 if dim == 2 else 3
    params = Parameters(shapes=f"{path},{path}", level=level, coarse_level=3)
    try:
        return load_shapes(params, PETSc.COMM_WORLD.tompi4py())
    except UserError as exc:
        return exc


def check_refusal(result, path: str) -> None:
    if isinstance(result, UserError):
        text = str(result)
        assert text.startswith(path + ":"), text
        assert "\n" not in text and "Traceback" not in text, text
    else:
        assert len(result) == 2


@pytest.mark.parametrize("kind", list(FORMATS))
def test_damaged_files_read_or_refused_in_one_line(files, kind):
    valid, damaged = files[kind]
    dim = 2 if kind in TWO_D else 3
    shapes = read_as_the_program(valid, dim)
    assert not isinstance(shapes, UserError), shapes
    assert shapes[0].dim == dim and shapes[0].mask.any()
    for path in damaged.values():
        check_refusal(read_as_the_program(path, dim), path)


@pytest.mark.parametrize("kind", ["npy", "npz", "nii", "nii.gz", "h5", "tif_float"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_refused(tmp_path, kind, bad):
    values = _ball().astype(np.float32)
    if kind == "tif_float":
        values = _disc().astype(np.float32)
    values.flat[values.size // 2] = bad
    path = str(tmp_path / f"bad{FORMATS[kind]}")
    if kind == "npy":
        np.save(path, values)
    elif kind == "npz":
        np.savez(path, values)
    elif kind in ("nii", "nii.gz"):
        nib.save(nib.Nifti1Image(values, np.eye(4)), path)
    elif kind == "h5":
        import h5py

        with h5py.File(path, "w", driver=None) as f:
            f["v"] = values
    else:
        Image.fromarray(values, mode="F").save(path)
    result = read_as_the_program(path, 2 if kind == "tif_float" else 3)
    assert isinstance(result, UserError), result
    assert str(result).startswith(path + ":") and "not finite" in str(result), result


def test_empty_and_pickled_arrays_refused(tmp_path):
    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    pickled = tmp_path / "objects.npy"
    np.save(pickled, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    zero = tmp_path / "zero.npy"
    np.save(zero, np.zeros((0, 4, 4)))
    for path, words in ((empty, "empty"), (pickled, "pickled"), (zero, "empty")):
        result = read_as_the_program(str(path), 3)
        assert isinstance(result, UserError) and words in str(result), result
        assert str(result).startswith(str(path) + ":"), result


def _one_error_line_or_success(result, ranks: int = 1) -> None:
    output = result.stdout + result.stderr
    assert "Traceback" not in output, output[-3000:]
    if result.returncode == 0:
        return
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: error:")]
    assert result.returncode == 2, output[-3000:]
    assert len(lines) == 1, result.stderr


@pytest.mark.parametrize("kind", list(FORMATS))
def test_program_on_damaged_file(files, tmp_path, kind):
    _, damaged = files[kind]
    path = damaged["half"]
    args = RUN if kind in TWO_D else RUN_3D
    result = run_cli([path, path, *args, "-outdir", str(tmp_path / "out")], timeout=120)
    _one_error_line_or_success(result)
    if result.returncode == 2:
        assert path in result.stderr


@pytest.mark.parametrize("kind", ["png", "nii.gz", "stl_binary"])
def test_program_on_valid_file(files, tmp_path, kind):
    valid, _ = files[kind]
    args = RUN if kind in TWO_D else RUN_3D
    result = run_cli([valid, valid, *args, "-outdir", str(tmp_path / "out")], timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Traceback" not in result.stderr


def test_program_on_two_ranks(files, tmp_path):
    """One damaged file on 2 ranks: one error line, exit status 2, no traceback."""
    path = files["npy"][1]["flip_head"]
    result = run_cli([path, path, *RUN_3D, "-outdir", str(tmp_path / "out")], ranks=2,
                     timeout=120)
    _one_error_line_or_success(result, ranks=2)


@pytest.mark.mpi
def test_damaged_files_refused_on_every_rank(tmp_path_factory):
    """Under mpirun: every rank agrees on the refusal of a damaged file (collective)."""
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    folder = comm.bcast(str(tmp_path_factory.mktemp("fuzz-mpi")) if comm.rank == 0 else None)
    path = os.path.join(folder, "ball.nii.gz")
    if comm.rank == 0:
        _write(path, "nii.gz")
        with open(path, "rb") as f:
            data = f.read()
        with open(path, "wb") as f:
            f.write(data[: len(data) // 2])
    comm.Barrier()
    result = read_as_the_program(path, 3)
    assert isinstance(result, UserError) and str(result).startswith(path + ":"), result
