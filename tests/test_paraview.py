"""ParaView opens the XDMF output: arrays, ranges, bounds, sizes, and a rendered picture.

Runs ParaView's ``pvbatch`` on small 2D and 3D results with the XDMF 3 reader
(``Xdmf3ReaderS``; the legacy ``XDMFReader`` drops the cell data of the 2D "1 ny nx" grids).
Skipped when pvbatch is not installed (Debian: ``apt-get install paraview``).  Reading needs
no display; rendering runs under ``xvfb-run`` when there is no display (Debian's ParaView
renders through X), else with ``--force-offscreen-rendering`` (builds with EGL or OSMesa).
"""

import json
import os
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from problems import run_cli

PVBATCH = shutil.which("pvbatch")
pytestmark = pytest.mark.skipif(PVBATCH is None, reason="ParaView's pvbatch is not installed")

RUNS = {
    2: ["-level", "5", "-coarse_level", "4", "-max_it", "3", "-figures", "0"],
    3: ["-shapes", "cylinder:180,cylinder:120", "-level", "4", "-coarse_level", "3",
        "-max_it", "3", "-figures", "0"],
}

# Run by pvbatch: python3 script.py XDMF OUT_JSON OUT_NPY [PNG]
SCRIPT = r'''
import json
import sys

from paraview import servermanager
from paraview.simple import (ColorBy, Contour, GetActiveViewOrCreate, SaveScreenshot, Show,
                             Slice, Xdmf3ReaderS)
from vtk.util.numpy_support import vtk_to_numpy
import numpy as np

path, out_json, out_npy = sys.argv[1:4]
png = sys.argv[4] if len(sys.argv) > 4 else None
reader = Xdmf3ReaderS(FileName=[path])
reader.UpdatePipeline()
info = reader.GetDataInformation()
report = {
    "type": info.GetDataSetTypeAsString(),
    "points": info.GetNumberOfPoints(),
    "cells": info.GetNumberOfCells(),
    "bounds": list(info.GetBounds()),
    "point_arrays": {a.GetName(): {"components": a.GetNumberOfComponents(),
                                   "range": list(a.GetRange(0))} for a in reader.PointData},
    "cell_arrays": {a.GetName(): {"components": a.GetNumberOfComponents(),
                                  "range": list(a.GetRange(0))} for a in reader.CellData},
}
data = servermanager.Fetch(reader)
report["dimensions"] = list(data.GetDimensions())
report["point_1"] = list(data.GetPoint(1))
report["point_nx"] = list(data.GetPoint(data.GetDimensions()[0]))
np.save(out_npy, vtk_to_numpy(data.GetPointData().GetArray("V")))
if png:
    view = GetActiveViewOrCreate("RenderView")
    view.ViewSize = [900, 800]
    view.OrientationAxesVisibility = 1
    contour = Contour(Input=reader, ContourBy=["POINTS", "average_mask"], Isosurfaces=[0.5])
    contour.UpdatePipeline()
    report["contour_points"] = contour.GetDataInformation().GetNumberOfPoints()
    if info.GetBounds()[5] == info.GetBounds()[4]:  # 2D: the image, and the contour line
        shown = Show(reader, view)
        shown.SetRepresentationType("Surface")  # interpolated, not the nearest-voxel slice
        ColorBy(shown, ("POINTS", "V"))
        shown.SetScalarBarVisibility(view, True)
        line = Show(contour, view)
        ColorBy(line, None)
        line.AmbientColor = line.DiffuseColor = [1.0, 0.1, 0.1]
        line.LineWidth = 3.0
        view.CameraPosition = [0.5, 0.5, 3.0]
        view.CameraFocalPoint = [0.5, 0.5, 0.0]
        view.CameraViewUp = [0.0, 1.0, 0.0]
    else:  # 3D: the average object's surface over the slice z = 1/2 coloured by V
        cut = Slice(Input=reader)
        cut.SliceType.Origin = [0.5, 0.5, 0.5]
        cut.SliceType.Normal = [0.0, 0.0, 1.0]
        shown = Show(cut, view)
        ColorBy(shown, ("POINTS", "V"))
        shown.SetScalarBarVisibility(view, True)
        surface = Show(contour, view)
        ColorBy(surface, None)
        surface.AmbientColor = surface.DiffuseColor = [0.95, 0.6, 0.3]
        view.CameraPosition = [1.9, -1.6, 1.8]
        view.CameraFocalPoint = [0.5, 0.5, 0.5]
        view.CameraViewUp = [0.0, 0.0, 1.0]
    view.ResetCamera()
    SaveScreenshot(png, view, ImageResolution=[900, 800])
with open(out_json, "w") as f:
    json.dump(report, f)
'''


def pvbatch(args, render: bool, timeout: float = 300):
    """Run pvbatch on SCRIPT; with ``render``, under xvfb-run when there is no display."""
    env = dict(os.environ)
    for key in list(env):  # a test under mpirun must not hand its MPI job to pvbatch
        if key.startswith(("OMPI_", "PMIX_")):
            del env[key]
    cmd = [PVBATCH]
    if render and not env.get("DISPLAY"):
        xvfb = shutil.which("xvfb-run")
        cmd = [xvfb, "-a", PVBATCH] if xvfb else [PVBATCH, "--force-offscreen-rendering"]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=timeout,
                          env=env)


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def run(request, tmp_path_factory):
    dim = request.param
    folder = tmp_path_factory.mktemp(f"paraview{dim}d")
    out = folder / "out"
    result = run_cli([*RUNS[dim], "-outdir", str(out)], timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    script = folder / "check.py"
    script.write_text(SCRIPT)
    return dim, folder, out, script


def read_report(path):
    with open(path) as f:
        return json.load(f)


def test_paraview_reads_the_xdmf(run):
    dim, folder, out, script = run
    report_path, values_path = folder / "read.json", folder / "V.npy"
    result = pvbatch([str(script), str(out / "average.xdmf"), str(report_path),
                      str(values_path)], render=False)
    assert result.returncode == 0, result.stdout + result.stderr
    report = read_report(report_path)
    with h5py.File(out / "average.h5", "r") as f:
        n = int(f.attrs["nodes"])
        shapes = int(f.attrs["n_shapes"])
        V = f["V"][()]
        det = [f[f"det_{i}"][()] for i in range(shapes)]
    assert report["points"] == n**dim
    assert report["cells"] == (n - 1) ** dim
    assert report["dimensions"] == [n, n, n if dim == 3 else 1]
    bounds = np.array(report["bounds"]).reshape(3, 2)
    expected = np.array([[0.0, 1.0]] * dim + [[0.0, 0.0]] * (3 - dim))
    assert np.allclose(bounds, expected, atol=1e-12), bounds
    # x runs fastest: point 1 is one step along x, point n one step along y
    h = 1.0 / (n - 1)
    assert np.allclose(report["point_1"], [h, 0, 0]) and np.allclose(report["point_nx"], [0, h, 0])
    point_names = {"V", "average_mask"} | {f"{k}_{i}" for i in range(shapes) for k in
                                            ("input", "mask", "displacement", "deformed_mask")}
    cell_names = {f"{k}_{i}" for i in range(shapes) for k in
                  ("det", "length", "energy_density") + (("area",) if dim == 3 else ())}
    assert set(report["point_arrays"]) == point_names
    assert set(report["cell_arrays"]) == cell_names
    for i in range(shapes):
        assert report["point_arrays"][f"displacement_{i}"]["components"] == 3
        lo, hi = report["cell_arrays"][f"det_{i}"]["range"]
        assert 0 < lo <= hi and np.allclose([lo, hi], [det[i].min(), det[i].max()])
    lo, hi = report["point_arrays"]["V"]["range"]
    # the discrete minimiser's undershoot (no maximum principle; -0.029 measured here with
    # the default -h0 tangent, whose deformations compress more, -2.4e-3 with -h0 elastic)
    assert -0.05 <= lo < hi <= 1.0 + 1e-3, (lo, hi)
    # the values, in ParaView's point order, are the file's in C order
    assert np.array_equal(np.load(values_path), V.ravel())


def test_paraview_renders(run):
    from matplotlib import image

    dim, folder, out, script = run
    report_path, png = folder / "render.json", folder / f"average_{dim}d.png"
    result = pvbatch([str(script), str(out / "average.xdmf"), str(report_path),
                      str(folder / "V_render.npy"), str(png)], render=True)
    if result.returncode != 0 and "bad X server connection" in result.stderr:
        pytest.skip("pvbatch cannot render here (no display, no xvfb-run, no off-screen build)")
    assert result.returncode == 0, result.stdout + result.stderr
    assert read_report(report_path)["contour_points"] > 10
    rgb = image.imread(png)[..., :3]
    assert rgb.shape[:2] == (800, 900)
    assert rgb.std() > 0.05
    # the colour of the image (or slice) and of the object take a good part of the picture
    background = rgb[2, 2]
    assert np.mean(np.any(np.abs(rgb - background) > 0.05, axis=-1)) > 0.1
