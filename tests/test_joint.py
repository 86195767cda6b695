"""The joint segmentation and averaging of grey images (4.3): an edge that one image blurs
away is restored from the other images."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from problems import run_cli

N = 129  # pixels per side of the generated images
BLUR_FROM = 0.55  # the third image is blurred right of this (fraction of the width)
ELLIPSES = ((0.28, 0.2), (0.24, 0.24), (0.2, 0.28))  # semi-axes (x, y), fractions of N - 1


def _images(folder) -> list[str]:
    """Three ellipses as grey PNGs; the third's right side blurred by a Gaussian of sigma
    16 pixels, so that the separate segmentation (4.1) finds little of its edge there."""
    from PIL import Image
    from scipy import ndimage

    y, x = np.mgrid[0:N, 0:N] / (N - 1)
    paths = []
    for k, (rx, ry) in enumerate(ELLIPSES):
        image = ((((x - 0.5) / rx) ** 2 + ((y - 0.5) / ry) ** 2) <= 1.0).astype(float)
        if k == 2:
            image = np.where(x > BLUR_FROM, ndimage.gaussian_filter(image, 16.0), image)
        path = folder / f"ellipse{k}.png"
        Image.fromarray((np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)).save(path)
        paths.append(str(path))
    return paths


def edge_dice(average_h5, i: int = 2) -> tuple[float, float]:
    """Dice of input i's edge set {v_i < 1/2} against the band within 1.5 node spacings of
    its true ellipse, on the blurred side and on the sharp side of the image."""
    with h5py.File(average_h5, "r") as f:
        v = f[f"input_{i}"][...]
        M, off = f.attrs[f"frame_matrix_{i}"], f.attrs[f"frame_offset_{i}"]
    n = v.shape[0]
    h = 1.0 / (n - 1)
    rows, cols = np.mgrid[0:n, 0:n]
    pixel = np.stack([cols * h, rows * h], axis=-1) @ M.T + off  # Omega -> pixels (x, y)
    rx, ry = (a * (N - 1) for a in ELLIPSES[i])
    c = 0.5 * (N - 1)
    r = np.hypot((pixel[..., 0] - c) / rx, (pixel[..., 1] - c) / ry)
    band = np.abs(r - 1.0) * min(rx, ry) <= 1.5 * M[0, 0] * h
    blurred = pixel[..., 0] > BLUR_FROM * (N - 1)
    edge = v < 0.5

    def dice(side):
        a, b = edge & side, band & side
        return 2.0 * (a & b).sum() / max(a.sum() + b.sum(), 1)

    return dice(blurred), dice(~blurred)


@pytest.mark.parametrize("ranks", [1, 2])
def test_joint_model_restores_a_blurred_edge(tmp_path, ranks):
    """Separate segmentation (-grey 1) against the joint model (-joint 1), the same inputs
    and weights: the joint v_i finds the blurred edge far better and the sharp edges no
    worse; the energy of every alternation is below the one before."""
    import json

    paths = _images(tmp_path)
    common = ["-level", "6", "-gamma", "1e9", "-figures", "0"]
    scores = {}
    for mode in ("grey", "joint"):
        out = tmp_path / mode
        result = run_cli([*paths, f"-{mode}", "1", *common, "-outdir", str(out)],
                         ranks=ranks, timeout=300)
        assert result.returncode == 0, result.stderr[-3000:]
        scores[mode] = edge_dice(out / "average.h5")
        history = json.load(open(out / "summary.json"))["history"]
        for level in {h["level"] for h in history}:
            energies = [h["energy"] for h in history if h["level"] == level]
            assert all(b <= a * (1 + 1e-12) for a, b in zip(energies, energies[1:])), level
    print(f"\nedge-band Dice (blurred side, sharp side): separate {scores['grey']}, "
          f"joint {scores['joint']}")
    (sep_blurred, sep_sharp), (joint_blurred, joint_sharp) = scores["grey"], scores["joint"]
    assert sep_blurred < 0.2  # the separate segmentation misses most of the blurred edge
    assert joint_blurred > sep_blurred + 0.25
    assert joint_sharp > sep_sharp - 0.02


def test_grey_volume_with_a_window(tmp_path):
    """A CT-like NIfTI volume (an ellipsoid of 40 HU in air at -1000 HU) read with -grey 1
    and the window -200,300: a GreyShape whose mask is the thresholding reader's and whose
    grey values are about 1 in the object and 0 outside; an empty window and malformed
    pairs are refused."""
    import nibabel as nib

    from petscavg.errors import UserError
    from petscavg.inputs.grey import GreyShape
    from petscavg.inputs.readers import read_shapes
    from petscavg.inputs.sources import number_pair

    n = 40
    z, y, x = np.mgrid[0:n, 0:n, 0:n] / (n - 1)
    ct = np.full((n, n, n), -1000.0)
    ct[((x - 0.5) / 0.3) ** 2 + ((y - 0.5) / 0.25) ** 2 + ((z - 0.5) / 0.2) ** 2 <= 1] = 40.0
    path = str(tmp_path / "ct.nii.gz")
    nib.save(nib.Nifti1Image(ct.astype(np.int16), np.diag([1.5, 1.5, 2.0, 1.0])), path)
    shape, = read_shapes([path], resolution=33, grey=True, grey_window=(-200.0, 300.0))
    assert isinstance(shape, GreyShape) and shape.dim == 3
    inside = shape.grey[shape.mask]
    assert abs(np.median(inside) - 1.0) < 0.05 and abs(np.median(shape.grey[~shape.mask])) < 0.05
    plain, = read_shapes([path], resolution=33, threshold=0.5)
    assert np.array_equal(shape.mask, plain.mask) and shape.mask.any()
    with pytest.raises(UserError, match="uniform"):  # all clipped to 0
        read_shapes([path], resolution=33, grey=True, grey_window=(2000.0, 3000.0))
    with pytest.raises(UserError, match="empty window"):  # both percentiles in the air
        read_shapes([path], resolution=33, grey=True, grey_percentiles=(0.0, 1.0))
    for text, within, match in (("1", None, "two numbers"), ("5,2", None, "hi must be above"),
                                ("-1,99", (0.0, 100.0), "must lie in")):
        with pytest.raises(UserError, match=match):
            number_pair("grey_percentiles", text, within)


def test_joint_options_checked():
    """-joint 1 implies -grey 1 and homogeneous elasticity (4.3) unless -elastic_domain is
    given, and refuses -descent reduced with one line."""
    from petsc4py import PETSc

    from petscavg.errors import UserError
    from petscavg.options import Parameters, read_parameters

    with pytest.raises(UserError, match="descent reduced"):
        Parameters(joint=True, grey=True, descent="reduced").validate()
    opts = PETSc.Options()
    try:
        opts.setValue("joint", "1")
        params = read_parameters(["a.png"])
        assert params.grey and params.homogeneous
        opts.setValue("elastic_domain", "object")
        assert not read_parameters(["a.png"]).homogeneous
    finally:
        opts.delValue("joint")
        opts.delValue("elastic_domain")
    result = run_cli(["a.png", "b.png", "-joint", "1", "-descent", "reduced"], timeout=120)
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: ")]
    assert result.returncode == 2 and len(lines) == 1 and "descent reduced" in lines[0]


def test_joint_restart_is_exact(tmp_path):
    """SIGTERM a -joint 1 run after a checkpoint within its last level, restart it: the
    fields (V, the displacements and the jointly segmented v_i) and every energy are
    bitwise those of the uninterrupted run."""
    import json

    from test_restart import _interrupt

    paths = _images(tmp_path)
    extra = [*paths, "-joint", "1", "-gamma", "1e9", "-checkpoint_every", "10"]
    run = ["-level", "6", "-coarse_level", "5", "-figures", "0", "-gtol", "1e-4",
           "-max_it", "60", "-h0_renew", "3", *extra]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    result = run_cli([*run, "-outdir", str(whole)], timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "L6 it  30" in result.stdout  # long enough to be cut after alternation 10
    rc, err = _interrupt(cut, 1, lambda c: (c.get("mid") or {}).get("level") == 6, extra)
    assert rc != 0 and "interrupted" in err and "-restart" in err, err[-2000:]
    again = run_cli([*run, "-restart", str(cut)], timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "restart: level 6 from alternation" in again.stdout
    names = ("V", "displacement_0", "displacement_2", "input_2", "mask_2")
    with h5py.File(whole / "average.h5", "r") as a, h5py.File(cut / "average.h5", "r") as b:
        for name in names:
            assert np.array_equal(a[name][()], b[name][()]), name

    def energies(out):
        with open(out / "summary.json", encoding="utf-8") as f:
            return [h["energy"] for h in json.load(f)["history"]]

    assert energies(whole) == energies(cut)
