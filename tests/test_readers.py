"""Reading shapes from files: formats, the common frame, alignment and user errors.

Every file is generated in tmp_path; the tests marked ``data`` read ../shared/data and skip
when it is absent.  Tolerances are set from the node spacing h of the working grid: the
resampled boundary may move by a fraction of h, so an area is within c * perimeter * h and a
volume within c * surface * h.
"""

from __future__ import annotations

import logging
import os
import time

import meshio
import nibabel as nib
import numpy as np
import pytest
from PIL import Image
from scipy import ndimage
from scipy.spatial import ConvexHull

from petscavg.errors import UserError
from petscavg.inputs.meshes import voxelize_surface
from petscavg.inputs.paths import expand_inputs
from petscavg.inputs.readers import read_shapes
from petscavg.inputs.sources import keep_largest_components

DATA = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))


# ---------------------------------------------------------------------------------------------
# generated inputs


def disc_image(shape, centre, radius, inside=255, outside=0, dtype=np.uint8):
    """(rows, cols) image with a disc of pixel centres within ``radius`` of centre = (x, y)."""
    rows, cols = np.indices(shape)
    disc = (cols - centre[0]) ** 2 + (rows - centre[1]) ** 2 <= radius**2
    return np.where(disc, inside, outside).astype(dtype)


def egg_mask(shape, centre, angle_deg, a=40.0, b=20.0):
    """An ellipse with a bump on one end (no symmetry), rotated by angle, centre = (x, y)."""
    rows, cols = np.indices(shape)
    t = np.radians(angle_deg)
    dx, dy = cols - centre[0], rows - centre[1]
    u = np.cos(t) * dx + np.sin(t) * dy
    v = -np.sin(t) * dx + np.cos(t) * dy
    ellipse = (u / a) ** 2 + (v / b) ** 2 <= 1.0
    bump = (u - 0.7 * a) ** 2 + (v - 0.6 * b) ** 2 <= (0.45 * b) ** 2
    return ellipse | bump


def sphere_mesh(radius=10.0, centre=(3.0, 4.0, 5.0), n=1500):
    """Convex hull of Fibonacci points on a sphere, outward: (points, triangles, volume)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = np.pi * (1.0 + 5.0**0.5) * i
    points = radius * np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi),
                            np.cos(phi)] + centre
    hull = ConvexHull(points)
    tri = hull.simplices.copy()
    p = points[tri]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    inward = np.einsum("ij,ij->i", normal, p[:, 0] - np.asarray(centre)) < 0
    tri[inward] = tri[inward][:, [0, 2, 1]]
    return points, tri, hull.volume


def box_mesh(lo, hi, quads=False):
    """Axis-aligned box surface, outward oriented, as triangles or quads."""
    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
    points = np.asarray(lo, float) + corners * (np.asarray(hi, float) - np.asarray(lo, float))
    faces = np.array([[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2],
                      [1, 3, 7, 5]])
    if quads:
        return points, faces
    return points, np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])


def write_nifti(path, data, zooms, flip_x=True, origin=(-40.0, 10.0, 25.0)):
    """NIfTI with voxel sizes ``zooms`` (mm), optionally a flipped first axis."""
    affine = np.diag([*zooms, 1.0])
    affine[:3, 3] = origin
    if flip_x:
        affine[0, 0] = -zooms[0]
    img = nib.Nifti1Image(data, affine)
    img.header.set_xyzt_units("mm")
    nib.save(img, str(path))
    return affine


def mask_centroid_physical(shape):
    """Centroid of a returned mask, mapped to physical coordinates by its Frame."""
    idx = np.argwhere(shape.mask)[:, ::-1] * shape.spacing  # (x, y[, z]) in Omega
    return shape.frame.to_physical(idx.mean(axis=0)[None])[0]


def physical_measure(shape):
    """Area / volume of a returned mask in physical units (|det| of the frame per Omega unit)."""
    return shape.volume * abs(np.linalg.det(shape.frame.matrix))


def node_length(shape):
    """Physical length of one node step of the working grid."""
    return shape.spacing * abs(np.linalg.det(shape.frame.matrix)) ** (1.0 / shape.dim)


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


# ---------------------------------------------------------------------------------------------
# images


@pytest.mark.parametrize("suffix", [".png", ".gif", ".tif", ".bmp", ".pgm", ".jpg"])
def test_image_formats_disc_area(tmp_path, suffix):
    radius = 30.0
    image = disc_image((120, 150), centre=(60.0, 70.0), radius=radius)
    path = tmp_path / f"disc{suffix}"
    Image.fromarray(image).save(path)
    (shape,) = read_shapes([str(path)], resolution=65)
    assert shape.dim == 2 and shape.mask.shape == (65, 65)
    assert np.allclose(shape.origin, 0) and shape.spacing == pytest.approx(1 / 64)
    assert shape.frame.units == "pixel"
    h = node_length(shape)  # about 1.1 pixel
    # a digitised disc's area is within O(R^(2/3)) pixels of pi R^2; blurring and thresholding
    # moves the boundary by a small fraction of a node: allow 0.1 h along the perimeter
    assert abs(physical_measure(shape) - np.pi * radius**2) < 0.1 * 2 * np.pi * radius * h
    assert np.allclose(mask_centroid_physical(shape), (60.0, 70.0), atol=0.25 * h)


def test_polarity_colour_and_alpha(tmp_path):
    """Dark object on light border, a colour image and an alpha-only image give the same disc."""
    radius = 25.0
    disc = disc_image((100, 100), (50.0, 45.0), radius, inside=1, outside=0).astype(bool)
    dark = np.where(disc, 20, 230).astype(np.uint8)
    Image.fromarray(dark).save(tmp_path / "dark.png")
    rgb = np.zeros((100, 100, 3), np.uint8)
    rgb[disc] = (200, 30, 40)
    rgb[~disc] = (10, 10, 90)
    Image.fromarray(rgb).save(tmp_path / "colour.png")
    rgba = np.zeros((100, 100, 4), np.uint8)
    rgba[..., :3] = 128
    rgba[..., 3] = np.where(disc, 255, 0)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "alpha.png")
    names = [str(tmp_path / n) for n in ("dark.png", "colour.png", "alpha.png")]
    shapes = read_shapes(names, resolution=65, align="none")
    for s in shapes:
        assert iou(s.mask, shapes[0].mask) > 0.99
        tolerance = 0.1 * 2 * np.pi * radius * node_length(s)
        assert abs(physical_measure(s) - np.pi * radius**2) < tolerance


TWO_DISCS = (((120.0, 150.0), 60.0), ((345.0, 150.0), 60.0))  # ((x, y), radius), pixels


def two_discs_image(dim_value):
    """(300, 480) image: a dim disc (value ``dim_value``) and a bright one (255) on black."""
    image = np.zeros((300, 480), np.uint8)
    for (centre, radius), value in zip(TWO_DISCS, (dim_value, 255)):
        image[disc_image(image.shape, centre, radius, 1, 0).astype(bool)] = value
    return image


def known_discs_mask(shape, discs):
    """The discs evaluated at the nodes of a returned mask, through its frame: node
    mask[j, i] sits at w = spacing * (i, j) in Omega, at frame.to_physical(w) in the image."""
    rows, cols = np.indices(shape.mask.shape)
    omega = np.stack([cols.ravel(), rows.ravel()], axis=1) * shape.spacing + shape.origin
    physical = shape.frame.to_physical(omega)
    inside = np.zeros(len(physical), bool)
    for centre, radius in discs:
        inside |= np.linalg.norm(physical - np.asarray(centre), axis=1) <= radius
    return inside.reshape(shape.mask.shape)


def test_grey_threshold_and_otsu(tmp_path):
    """Explicit thresholds pick phases by normalised intensity; Otsu's threshold separates the
    background from both discs when that split has the larger between-class variance, and
    only the bright disc when the dim one is close to the background."""
    path = tmp_path / "grey.png"
    Image.fromarray(two_discs_image(150)).save(path)
    both = read_shapes([str(path)], resolution=65, threshold=0.2, align="none")[0]
    bright = read_shapes([str(path)], resolution=65, threshold=0.7, align="none")[0]
    area = np.pi * TWO_DISCS[0][1] ** 2
    assert physical_measure(both) == pytest.approx(2 * area, rel=0.08)
    assert physical_measure(bright) == pytest.approx(area, rel=0.08)
    assert mask_centroid_physical(bright) == pytest.approx(TWO_DISCS[1][0], abs=1.0)
    otsu = read_shapes([str(path)], resolution=65)[0]
    _, components = ndimage.label(otsu.mask)
    assert components == 2
    score = iou(otsu.mask, known_discs_mask(otsu, TWO_DISCS))
    assert score >= 0.99, score
    # grey 90 of 255: {0, 90} against {255} separates the classes better (Otsu's criterion
    # w0 w1 (m1 - m0)^2 is 4420 against 3934 for {0} against {90, 255})
    Image.fromarray(two_discs_image(90)).save(path)
    otsu = read_shapes([str(path)], resolution=65)[0]
    _, components = ndimage.label(otsu.mask)
    assert components == 1
    score = iou(otsu.mask, known_discs_mask(otsu, TWO_DISCS[1:]))
    assert score >= 0.99, score


def test_image_convention_unflipped(tmp_path):
    """x = column, y = row: a mask is the image resampled, not flipped (origin='upper' view)."""
    image = np.zeros((60, 100), np.uint8)
    image[5:25, 10:30] = 255  # big square top left
    image[45:55, 80:90] = 255  # small square bottom right
    path = tmp_path / "squares.png"
    Image.fromarray(image).save(path)
    (shape,) = read_shapes([str(path)], resolution=65, align="none", margin=0.0)
    m = shape.mask
    top_left = m[: m.shape[0] // 2, : m.shape[1] // 2].sum()
    bottom_right = m[m.shape[0] // 2:, m.shape[1] // 2:].sum()
    assert top_left > 3 * bottom_right > 0
    # the frame maps Omega to pixel coordinates: node (i, j) -> (x, y) = (column, row)
    corners = shape.frame.to_physical(np.array([[0.0, 0.0], [1.0, 1.0]]))
    # object pixels cover x in [9.5, 89.5] (80 px, the longest side) and y in [4.5, 54.5]
    assert np.allclose(shape.frame.matrix, np.eye(2) * 80.0)
    assert np.allclose(corners, [[9.5, 29.5 - 40.0], [89.5, 29.5 + 40.0]])


def test_alignment_principal_2d(tmp_path):
    """A translated and rotated copy of an asymmetric shape aligns; frames undo the alignment."""
    a = egg_mask((200, 240), centre=(100.0, 90.0), angle_deg=0.0)
    b = egg_mask((220, 260), centre=(150.0, 120.0), angle_deg=35.0)
    Image.fromarray((a * 255).astype(np.uint8)).save(tmp_path / "a.png")
    Image.fromarray((b * 255).astype(np.uint8)).save(tmp_path / "b.tif")
    names = [str(tmp_path / "a.png"), str(tmp_path / "b.tif")]
    aligned = read_shapes(names, resolution=129, align="principal")
    centred = read_shapes(names, resolution=129, align="centroid")
    kept = read_shapes(names, resolution=129, align="none")
    assert iou(aligned[0].mask, aligned[1].mask) > 0.96
    assert iou(centred[0].mask, centred[1].mask) < 0.85
    assert iou(kept[0].mask, kept[1].mask) < 0.5
    for shapes in (aligned, centred, kept):
        for s, source in zip(shapes, (a, b)):
            rows, cols = np.nonzero(source)
            true = np.array([cols.mean(), rows.mean()])
            assert np.allclose(mask_centroid_physical(s), true, atol=0.5)
            assert np.linalg.det(s.frame.matrix) > 0  # proper: no mirror
    # principal: the long axis of the shape lies along x in Omega
    rows, cols = np.nonzero(aligned[1].mask)
    assert np.ptp(cols) > 1.6 * np.ptp(rows)


def test_align_none_keeps_positions_and_frame(tmp_path):
    """Without alignment all shapes share one frame; relative positions are kept."""
    Image.fromarray(disc_image((200, 200), (50, 60), 15)).save(tmp_path / "one.png")
    Image.fromarray(disc_image((200, 200), (150, 140), 25)).save(tmp_path / "two.png")
    one, two = read_shapes([str(tmp_path / "one.png"), str(tmp_path / "two.png")],
                           resolution=97, align="none", margin=0.1)
    assert np.allclose(one.frame.matrix, two.frame.matrix)
    assert np.allclose(one.frame.offset, two.frame.offset)
    assert np.allclose(mask_centroid_physical(one), (50, 60), atol=0.3)
    assert np.allclose(mask_centroid_physical(two), (150, 140), atol=0.3)
    # the common box spans x from 35 - 0.5 to 175 + 0.5 px, with 10 % margins on each side
    assert one.frame.matrix[0, 0] == pytest.approx(141.0 * 1.2)


# ---------------------------------------------------------------------------------------------
# volumes


def test_nifti_anisotropic_sphere_is_round(tmp_path):
    zooms = (2.0, 1.0, 1.5)
    radius = 12.0
    centre_mm = np.array([-30.0, 35.0, 50.0])
    shape_ijk = (30, 50, 30)
    affine = np.diag([-zooms[0], zooms[1], zooms[2], 1.0])
    affine[:3, 3] = (0.0, 10.0, 25.0)
    ijk = np.stack(np.indices(shape_ijk), axis=-1).reshape(-1, 3)
    xyz = ijk @ affine[:3, :3].T + affine[:3, 3]
    data = (np.linalg.norm(xyz - centre_mm, axis=1) <= radius).reshape(shape_ijk).astype(np.uint8)
    img = nib.Nifti1Image(data, affine)
    img.header.set_xyzt_units("mm")
    path = tmp_path / "sphere.nii.gz"
    nib.save(img, str(path))
    (shape,) = read_shapes([str(path)], resolution=49)
    assert shape.frame.units == "mm" and shape.mask.shape == (49, 49, 49)
    h = node_length(shape)
    # the anti-aliasing blur (sigma up to 1 mm here) moves a convex boundary inwards by about
    # sigma^2 / R = 0.08 mm: allow 0.1 mm over the surface
    volume = physical_measure(shape)
    assert abs(volume - 4 / 3 * np.pi * radius**3) < 0.1 * 4 * np.pi * radius**2
    assert np.allclose(mask_centroid_physical(shape), centre_mm, atol=0.5)
    # round: equal extents (in nodes) along x, y and z, and nearly equal second moments
    idx = np.argwhere(shape.mask).astype(float)
    extents = np.ptp(idx, axis=0) * h
    assert np.ptp(extents) <= 2.0 * h + 1e-9, extents
    variances = idx.var(axis=0)
    assert variances.max() / variances.min() < 1.1


def test_npy_npz_h5_voxel_arrays(tmp_path):
    h5py = pytest.importorskip("h5py")
    vol = np.zeros((30, 20, 16), np.uint8)  # (z, y, x)
    vol[5:25, 6:16, 4:10] = 1  # 20 x 10 x 6 voxels: z, y, x
    np.save(tmp_path / "box.npy", vol)
    np.savez(tmp_path / "box.npz", other=vol * 0 + 1, box=vol)
    with h5py.File(tmp_path / "box.h5", "w") as f:
        f.create_dataset("group/box", data=vol)
        f.create_dataset("z_last", data=vol * 0)
    names = [str(tmp_path / "box.npy"), str(tmp_path / "box.npz") + ":box",
             str(tmp_path / "box.h5"), str(tmp_path / "box.h5") + ":/group/box"]
    shapes = read_shapes(names, resolution=41, align="none")
    for s in shapes:
        assert s.frame.units == "voxel" and s.dim == 3
        assert iou(s.mask, shapes[0].mask) == 1.0
        assert physical_measure(s) == pytest.approx(1200, rel=0.12)
        # C order (z, y, x): the longest side (20 voxels) is along z
        idx = np.argwhere(s.mask)
        ext = (np.ptp(idx, axis=0) + 1) * node_length(s)
        assert np.allclose(ext, (20, 10, 6), atol=1.5 * node_length(s))
    assert shapes[0].name.endswith("box.npy")
    assert np.allclose(mask_centroid_physical(shapes[0]), (6.5, 10.5, 14.5), atol=0.2)


def test_labels_and_components(tmp_path):
    vol = np.zeros((40, 40, 40), np.int16)
    vol[4:14, 4:14, 4:14] = 1  # 1000 voxels
    vol[20:24, 20:24, 20:24] = 2  # 64 voxels
    vol[28:36, 4:12, 4:12] = 3  # 512 voxels
    vol[28:32, 28:32, 28:32] = 3  # 64 voxels, a second component of label 3
    path = tmp_path / "labels.nii"
    write_nifti(path, vol, (1.0, 1.0, 1.0), flip_x=False)
    (two,) = read_shapes([str(path)], resolution=33, label="2", align="none", margin=0.5)
    assert physical_measure(two) == pytest.approx(64, rel=0.35)
    one_two = read_shapes([str(path)], resolution=65, label="1,2", align="none")[0]
    assert physical_measure(one_two) == pytest.approx(1064, rel=0.1)
    three_all = read_shapes([str(path)], resolution=65, label="3", align="none")[0]
    three_big = read_shapes([str(path)], resolution=65, label="3", components=1, align="none")[0]
    assert physical_measure(three_all) == pytest.approx(576, rel=0.12)
    assert physical_measure(three_big) == pytest.approx(512, rel=0.12)
    every = read_shapes([str(path)], resolution=65, components=2, align="none")[0]
    assert physical_measure(every) == pytest.approx(1512, rel=0.1)
    with pytest.raises(UserError, match=r"labels\.nii.*label 7.*labels present: 0, 1, 2, 3"):
        read_shapes([str(path)], resolution=33, label="7")


def test_keep_largest_components_ties_deterministic():
    m = np.zeros((10, 10), bool)
    m[1:3, 1:3] = m[6:8, 6:8] = m[1:4, 6:9] = True
    kept = keep_largest_components(m, 2)
    assert kept[1:4, 6:9].all() and kept[1:3, 1:3].all() and not kept[6:8, 6:8].any()


# ---------------------------------------------------------------------------------------------
# meshes


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj", ".off", ".vtu", ".vtk"])
def test_mesh_formats_sphere_volume(tmp_path, suffix, caplog):
    points, tri, volume = sphere_mesh()
    path = tmp_path / f"sphere{suffix}"
    meshio.write_points_cells(str(path), points, [("triangle", tri)])
    with caplog.at_level(logging.WARNING, logger="petscavg.inputs.readers"):
        (shape,) = read_shapes([str(path)], resolution=65, align="centroid")
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert shape.frame.units == "mesh"
    h = node_length(shape)
    # nodes are classified exactly; counting them is a midpoint rule, error << surface * h
    assert abs(physical_measure(shape) - volume) < 0.05 * 4 * np.pi * 10.0**2 * h
    assert np.allclose(mask_centroid_physical(shape), (3, 4, 5), atol=0.1 * h)


def test_mesh_quads_box(tmp_path):
    points, quads = box_mesh((0.0, 0.0, 0.0), (40.0, 20.0, 10.0), quads=True)
    path = tmp_path / "box.vtu"
    meshio.write_points_cells(str(path), points, [("quad", quads)])
    (shape,) = read_shapes([str(path)], resolution=65, align="none")
    h = node_length(shape)
    assert abs(physical_measure(shape) - 8000) < 2200 * h
    ext = (np.ptp(np.argwhere(shape.mask), axis=0) + 1) * h
    assert np.allclose(ext, (10, 20, 40), atol=1.01 * h)


def test_open_mesh_warns_and_still_voxelises(tmp_path, caplog):
    points, tri, volume = sphere_mesh()
    path = tmp_path / "open.stl"
    meshio.write_points_cells(str(path), points, [("triangle", tri[1:])])
    with caplog.at_level(logging.WARNING, logger="petscavg.inputs.readers"):
        (shape,) = read_shapes([str(path)], resolution=65)
    messages = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("open.stl" in m and "not closed" in m and "3 open edges" in m for m in messages)
    closed_path = tmp_path / "closed.stl"
    meshio.write_points_cells(str(closed_path), points, [("triangle", tri)])
    (closed,) = read_shapes([str(closed_path)], resolution=65)
    assert iou(shape.mask, closed.mask) > 0.999


def test_flipped_faces_give_the_same_mask(tmp_path):
    points, tri, _ = sphere_mesh()
    rng = np.random.default_rng(0)
    flipped = tri.copy()
    some = rng.random(len(tri)) < 0.3
    flipped[some] = flipped[some][:, [0, 2, 1]]
    meshio.write_points_cells(str(tmp_path / "good.ply"), points, [("triangle", tri)])
    meshio.write_points_cells(str(tmp_path / "flipped.ply"), points, [("triangle", flipped)])
    good, bad = read_shapes([str(tmp_path / "good.ply"), str(tmp_path / "flipped.ply")],
                            resolution=65, align="principal")
    assert np.array_equal(good.mask, bad.mask)


def test_voxelize_surface_watertight_on_nodes():
    """Faces, edges and vertices exactly on nodes: every ray column sees an even count."""
    points, tri = box_mesh((2.0, 3.0, 1.0), (6.0, 5.0, 7.0))
    mask = voxelize_surface(points, tri, (9, 9, 9))
    strictly_inside = 3 * 1 * 5
    closed = 5 * 3 * 7
    assert strictly_inside <= mask.sum() <= closed
    points, tri = box_mesh((1.5, 1.5, 1.5), (5.5, 4.5, 6.5))
    mask = voxelize_surface(points, tri, (9, 9, 9))
    expected = np.zeros((9, 9, 9), bool)
    expected[2:7, 2:5, 2:6] = True  # (z, y, x)
    assert np.array_equal(mask, expected)


def test_mesh_alignment_principal_3d(tmp_path):
    """A rotated, translated copy of an asymmetric mesh aligns with the original."""
    points, tri, _ = sphere_mesh(radius=1.0, centre=(0.0, 0.0, 0.0), n=800)
    egg = points * (20.0, 10.0, 6.0)
    egg[:, 0] += 6.0 * np.clip(egg[:, 1], 0, None) / 10.0  # bend: no symmetry plane
    egg[:, 2] += 3.0 * (egg[:, 0] / 20.0) ** 2
    angle = np.radians(40.0)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1]]) @ np.array([[1, 0, 0], [0, np.cos(1.0), -np.sin(1.0)],
                                            [0, np.sin(1.0), np.cos(1.0)]])
    moved = egg @ rot.T + (100.0, -50.0, 30.0)
    meshio.write_points_cells(str(tmp_path / "a.stl"), egg, [("triangle", tri)])
    meshio.write_points_cells(str(tmp_path / "b.obj"), moved, [("triangle", tri)])
    a, b = read_shapes([str(tmp_path / "a.stl"), str(tmp_path / "b.obj")], resolution=49,
                       align="principal")
    assert iou(a.mask, b.mask) > 0.93
    # both frames map the aligned centroid back to each input's own centroid
    assert np.allclose(mask_centroid_physical(b) - mask_centroid_physical(a),
                       (100.0, -50.0, 30.0) + (rot - np.eye(3)) @ mask_centroid_physical(a),
                       atol=0.3)
    assert np.linalg.det(b.frame.matrix) > 0


# ---------------------------------------------------------------------------------------------
# errors: one UserError naming the file


def _expect_error(paths, match, **kw):
    kw.setdefault("resolution", 33)
    with pytest.raises(UserError, match=match):
        read_shapes([str(p) for p in paths], **kw)


def test_errors_name_the_file(tmp_path):
    Image.fromarray(disc_image((50, 50), (25, 25), 10)).save(tmp_path / "ok.png")
    np.save(tmp_path / "vol.npy", np.pad(np.ones((4, 4, 4), np.uint8), 3))
    _expect_error([tmp_path / "missing.png"], r"missing\.png: no such file")
    (tmp_path / "garbage.png").write_bytes(b"not an image at all")
    _expect_error([tmp_path / "garbage.png"], r"garbage\.png: not a readable image")
    (tmp_path / "garbage.nii.gz").write_bytes(b"\x00" * 100)
    _expect_error([tmp_path / "garbage.nii.gz"], r"garbage\.nii\.gz: cannot read")
    (tmp_path / "garbage.stl").write_text("solid x\nfacet normal oops\n")
    _expect_error([tmp_path / "garbage.stl"], r"garbage\.stl: ")
    (tmp_path / "shape.xyz").write_text("1 2 3\n")
    _expect_error([tmp_path / "shape.xyz"], r"shape\.xyz: unsupported file type '\.xyz'")
    _expect_error([tmp_path / "vol.npy", tmp_path / "ok.png"],
                  r"ok\.png: the input is 2D but .*vol\.npy is 3D")
    _expect_error([tmp_path / "ok.png", tmp_path / "vol.npy"],
                  r"vol\.npy: the input is 3D but .*ok\.png is 2D")
    _expect_error([tmp_path / "ok.png"], r"ok\.png: the input is 2D but 3D", dim=3)
    Image.fromarray(np.full((20, 20), 77, np.uint8)).save(tmp_path / "uniform.png")
    _expect_error([tmp_path / "uniform.png"], r"uniform\.png: the image is uniform")
    _expect_error([tmp_path / "ok.png"], r"ok\.png: the object mask is empty after thresholding",
                  threshold=1.0)
    np.save(tmp_path / "zeros.npy", np.zeros((5, 5, 5)))
    _expect_error([tmp_path / "zeros.npy"], r"zeros\.npy: the object mask is empty after label")
    np.save(tmp_path / "ones.npy", np.ones((5, 5, 5)))
    _expect_error([tmp_path / "ones.npy"], r"ones\.npy: the object fills the whole image")
    _expect_error([tmp_path / "vol.npy"],
                  r"vol\.npy: label 2 does not occur \(labels present: 0, 1\)", label="2")
    lines = [("line", np.array([[0, 1], [1, 2]]))]
    meshio.write_points_cells(str(tmp_path / "lines.vtu"), np.eye(3), lines)
    _expect_error([tmp_path / "lines.vtu"], r"lines\.vtu: the mesh has no triangles")
    tiny = np.zeros((64, 64, 64), bool)
    tiny[0, 0, 0] = tiny[63, 63, 63] = True
    np.save(tmp_path / "specks.npy", tiny)
    _expect_error([tmp_path / "specks.npy"], r"specks\.npy: the object vanishes", resolution=5)
    (tmp_path / "box.h5").write_bytes(b"")
    h5py = pytest.importorskip("h5py")
    with h5py.File(tmp_path / "box.h5", "w") as f:
        f.create_dataset("a", data=np.pad(np.ones((3, 3, 3)), 2))
    _expect_error([str(tmp_path / "box.h5") + ":/nothere"], r"box\.h5:/nothere: no such dataset")
    _expect_error([tmp_path / "ok.png"], r"resolution 2", resolution=2)
    _expect_error([tmp_path / "ok.png"], r"align 'diagonal'", align="diagonal")


def test_errors_are_one_line(tmp_path):
    (tmp_path / "bad.vtu").write_text("<VTKFile>\n<oops\n")
    with pytest.raises(UserError) as info:
        read_shapes([str(tmp_path / "bad.vtu")], resolution=17)
    assert "\n" not in str(info.value) and "bad.vtu" in str(info.value)


def test_damaged_files_refused_in_one_line(tmp_path):
    """What the fuzzing of tests/test_fuzz.py found, each refused naming the file."""
    (tmp_path / "cut.off").write_text("OFF\n# a comment, then the file ends\n")
    _expect_error([tmp_path / "cut.off"], r"cut\.off: the OFF file ends before")  # meshio hangs
    binary = tmp_path / "cut.stl"
    meshio.write(str(binary), meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]),
                 file_format="stl", binary=True)
    binary.write_bytes(binary.read_bytes()[:100])
    _expect_error([binary], r"cut\.stl: a binary STL file of 1 triangles has 134 bytes")
    (tmp_path / "text.npy").write_text("not numpy")
    _expect_error([tmp_path / "text.npy"], r"text\.npy: not a \.npy file")
    (tmp_path / "empty.h5").write_bytes(b"")
    _expect_error([tmp_path / "empty.h5"], r"empty\.h5: the file is empty")
    (tmp_path / "far.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    _expect_error([tmp_path / "far.obj"], r"far\.obj: .*(points it does not have|cannot read)")
    grey = np.linspace(0, 1, 400, dtype=np.float32).reshape(20, 20)
    grey[3, 4] = np.nan
    Image.fromarray(grey, mode="F").save(tmp_path / "nan.tif")
    _expect_error([tmp_path / "nan.tif"], r"nan\.tif: 1 of 400 values are not finite \(1 NaN")
    np.save(tmp_path / "complex.npy", np.ones((5, 5, 5), complex))
    _expect_error([tmp_path / "complex.npy"], r"complex\.npy: the array holds complex values")


# ---------------------------------------------------------------------------------------------
# input lists


def test_expand_inputs(tmp_path):
    for name in ("b.png", "a.png", "c.gif"):
        (tmp_path / name).write_bytes(b"")
    sub = tmp_path / "lists"
    sub.mkdir()
    listing = "# shapes\n../c.gif\n\n../*.png\n" + str(tmp_path / "a.png") + "\n"
    (sub / "inputs.txt").write_text(listing)
    out = expand_inputs([str(tmp_path / "*.png"), str(sub / "inputs.txt"), "x.h5:/seg"])
    a, b, c = (str(tmp_path / n) for n in ("a.png", "b.png", "c.gif"))
    assert [os.path.normpath(p) for p in out] == [a, b, c, a, b, a, "x.h5:/seg"]
    with pytest.raises(UserError, match=r"nothing\*\.png: no file matches"):
        expand_inputs([str(tmp_path / "nothing*.png")])
    with pytest.raises(UserError, match=r"absent\.txt: no such list file"):
        expand_inputs([str(tmp_path / "absent.txt")])
    # a table of coordinates (outline landmarks, polygons) is not a list of files
    table = tmp_path / "shapes.txt"
    table.write_text("# x y\n1.0035 1.0102\n0.93 -603\n")
    with pytest.raises(UserError, match=r"shapes\.txt: line 2 holds numbers, not a file name"):
        expand_inputs([str(table)])


# ---------------------------------------------------------------------------------------------
# real data (../shared/data), never copied into the repository


def _data(*parts):
    path = os.path.join(DATA, *parts)
    if not os.path.exists(path):
        pytest.skip(f"{path} is absent")
    return path


@pytest.mark.data
def test_data_mpeg7_device0():
    folder = _data("2d", "mpeg7_ce_shape1")
    names = [os.path.join(folder, f"device0-{k}.gif") for k in range(1, 6)]
    shapes = read_shapes(names, resolution=129, align="principal")
    for name, s in zip(names, shapes):
        pixels = (np.asarray(Image.open(name).convert("L")) > 127).sum()  # white object on black
        assert physical_measure(s) == pytest.approx(pixels, rel=0.03)


@pytest.mark.data
def test_data_kits19_kidney():
    path = _data("3d_volumes", "kits19", "case_00002_segmentation.nii.gz")
    start = time.perf_counter()
    (kidney,) = read_shapes([path], resolution=65, label="1", components=1)
    elapsed = time.perf_counter() - start
    assert elapsed < 20
    assert kidney.frame.units == "mm" and kidney.mask.shape == (65, 65, 65)
    img = nib.load(path)
    seg = np.asanyarray(img.dataobj) == 1
    (box,) = ndimage.find_objects(seg.astype(np.uint8))
    labelled, n = ndimage.label(seg[box], structure=np.ones((3, 3, 3)))
    sizes = np.bincount(labelled.ravel())[1:]
    voxel = abs(np.linalg.det(img.affine[:3, :3]))
    expected = sizes.max() * voxel
    assert n >= 2
    assert physical_measure(kidney) == pytest.approx(expected, rel=0.08)
    largest = np.argwhere(labelled == np.argmax(sizes) + 1).mean(axis=0) + [b.start for b in box]
    centroid = img.affine[:3, :3] @ largest + img.affine[:3, 3]
    assert np.allclose(mask_centroid_physical(kidney), centroid, atol=node_length(kidney))


@pytest.mark.data
def test_data_visible_human_patellae(caplog):
    folder = _data("3d_meshes", "visible_human_bones")
    names = [os.path.join(folder, f"VHF_{side}_Bone_Patella_smooth.stl")
             for side in ("Left", "Right")]
    with caplog.at_level(logging.WARNING, logger="petscavg.inputs.readers"):
        left, right = read_shapes(names, resolution=65, align="principal")
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]  # closed meshes
    for name, s in zip(names, (left, right)):
        mesh = meshio.read(name)
        p = mesh.points[mesh.cells_dict["triangle"]].astype(float)
        exact = abs(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum()) / 6.0
        assert physical_measure(s) == pytest.approx(exact, rel=0.05)
    assert 0.7 < left.volume / right.volume < 1.4


@pytest.mark.data
def test_data_skimage_horse_dark_object():
    path = _data("2d", "skimage", "horse.png")
    (horse,) = read_shapes([path], resolution=129)
    dark = (np.asarray(Image.open(path).convert("L")) < 128).sum()
    assert physical_measure(horse) == pytest.approx(dark, rel=0.03)
    assert horse.mask.mean() < 0.5
