"""Post-processing: figures, surfaces, NIfTI volumes and fields on the inputs' rasters.

Small runs of the command-line program on inputs written here (two PNG images; one object
in two NIfTI files with different, non-trivial affines), then the products are checked
against what the inputs say; plus serial unit tests on synthetic fields.
"""

import json
import os

import h5py
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from problems import run_cli

from petscavg.post import nifti, surfaces
from petscavg.post.canvas import isometry_range
from petscavg.post.postprocess import postprocess
from petscavg.post.result import PostprocessError, run_on_root, run_spread
from petscavg.inputs.meshes import edge_counts
from petscavg.inputs.placement import Frame

FIGURES = ["inputs.png", "average.png", "deformations.png", "energy.png"]
SMALL_2D = ["-level", "5", "-coarse_level", "4", "-max_it", "5"]
SMALL_3D = ["-level", "5", "-coarse_level", "4", "-max_it", "3"]


def run_postprocess(args, ranks: int = 1, timeout: float = 300):
    """``python -m petscavg.post`` as a user runs it (under mpirun for ranks > 1)."""
    return run_cli(args, ranks=ranks, timeout=timeout, module="petscavg.post")


def assert_picture(path):
    """A PNG that is a picture: not one colour, and with a good share of non-white pixels."""
    from matplotlib import image

    assert os.path.exists(path), path
    rgb = image.imread(path)[..., :3]
    assert rgb.shape[0] > 200 and rgb.shape[1] > 200, (path, rgb.shape)
    assert float(rgb.std()) > 0.05, f"{path}: nearly uniform"
    inked = np.mean(np.any(rgb < 0.9, axis=-1))
    assert inked > 0.05, f"{path}: {inked:.1%} of the pixels are not white"


def image_masks():
    """Two binary images (90 x 120): a blob with a bump at the top right, a tilted ellipse."""
    r, c = np.mgrid[0:90, 0:120]
    blob = ((c - 50) / 35.0) ** 2 + ((r - 40) / 18.0) ** 2 < 1
    blob |= ((c - 78) / 10.0) ** 2 + ((r - 28) / 10.0) ** 2 < 1
    t = np.radians(25)
    u = np.cos(t) * (c - 62) + np.sin(t) * (r - 48)
    v = -np.sin(t) * (c - 62) + np.cos(t) * (r - 48)
    return [blob, (u / 30.0) ** 2 + (v / 20.0) ** 2 < 1]


@pytest.fixture(scope="module")
def image_run(tmp_path_factory):
    """A 2D run on two PNG images, with the figures, then ``python -m petscavg.post``."""
    from PIL import Image

    folder = tmp_path_factory.mktemp("images")
    paths = []
    for i, mask in enumerate(image_masks()):
        paths.append(str(folder / f"blob{i}.png"))
        Image.fromarray((mask * 255).astype(np.uint8)).save(paths[-1])
    out = folder / "out"
    result = run_cli([*paths, *SMALL_2D, "-outdir", str(out)], timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    again = run_postprocess([str(out)])
    assert again.returncode == 0, again.stdout + again.stderr
    return out, again


def nifti_inside(p):
    """An ellipsoid with a ball on one side, in world coordinates (mm)."""
    q = p - np.array([10.0, -5.0, 20.0])
    ellipsoid = (q[..., 0] / 14) ** 2 + (q[..., 1] / 9) ** 2 + (q[..., 2] / 7) ** 2 < 1
    ball = np.sum((q - [9.0, 5.0, 3.0]) ** 2, axis=-1) < 36.0
    return ellipsoid | ball


def nifti_affines():
    """Input 0: rotated 20 degrees about z, x flipped, anisotropic voxels; input 1: 1 mm."""
    t = np.radians(20)
    rotation = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    out = []
    for linear, shape in ((rotation @ np.diag([-1.1, 0.9, 1.4]), (40, 44, 30)),
                          (np.eye(3), (44, 36, 36))):
        affine = np.eye(4)
        affine[:3, :3] = linear
        affine[:3, 3] = np.array([12.0, -3.0, 21.0]) - linear @ ((np.array(shape) - 1) / 2)
        out.append((affine, shape))
    return out


@pytest.fixture(scope="module")
def nifti_run(tmp_path_factory):
    """A 3D run on the same object in two NIfTI files, post-processed in this process."""
    import nibabel as nib

    folder = tmp_path_factory.mktemp("nifti")
    paths = []
    for i, (affine, shape) in enumerate(nifti_affines()):
        index = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1)
        world = index @ affine[:3, :3].T + affine[:3, 3]
        img = nib.Nifti1Image(nifti_inside(world).astype(np.uint8), affine)
        img.header.set_xyzt_units("mm")
        paths.append(str(folder / f"object{i}.nii.gz"))
        nib.save(img, paths[-1])
    out = folder / "out"
    result = run_cli([*paths, *SMALL_3D, "-figures", "0", "-outdir", str(out)], timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    written = postprocess(str(out), PETSc.COMM_WORLD)
    return out, paths, written


# ---------------------------------------------------------------------------------------------
# 2D


def test_figures_2d(image_run):
    out, again = image_run
    for name in FIGURES:
        assert_picture(str(out / name))
        assert f"wrote {out / name}" in again.stdout


def test_input_frame_2d_matches_the_images(image_run):
    out, _ = image_run
    for i, mask in enumerate(image_masks()):
        with h5py.File(out / f"input_frame_{i}.h5", "r") as f:
            own = f[f"mask_{i}"][()]
            V = f["V"][()]
            average = f["average_mask"][()]
            deformed = f[f"deformed_mask_{i}"][()]
        assert own.shape == mask.shape == V.shape == average.shape == deformed.shape
        # the placement back onto the image: the input's own mask is the image, up to the
        # resolution of the 33^2 grid (about 3 pixels per node)
        iou = np.sum((own > 0.5) & mask) / np.sum((own > 0.5) | mask)
        assert iou > 0.9, iou
        # V is a phase field in [0, 1] up to the discrete minimiser's small undershoot
        # (no maximum principle for the Q1 system: -2.4e-3 seen with V = 1 on the boundary
        # and -h0 elastic, -0.029 and 1.0001 with the default -h0 tangent)
        assert -0.05 <= V.min() and V.max() <= 1.0 + 1e-3
        # the average object's area (pixels of this raster) lies between the inputs' areas
        # (both images have the same pixel size), within 10 %
        areas = [m.sum() for m in image_masks()]
        area = np.sum(average > 0.5)
        assert 0.9 * min(areas) <= area <= 1.1 * max(areas), (area, areas)


def test_postprocess_two_ranks(image_run):
    out, _ = image_run
    result = run_postprocess([str(out), "--det-range", "0.9,1.1"], ranks=2)
    assert result.returncode == 0, result.stdout + result.stderr
    for name in FIGURES:
        assert_picture(str(out / name))


def test_failure_on_rank_0_ends_every_rank(tmp_path):
    (tmp_path / "average.h5").write_bytes(b"not an HDF5 file")
    result = run_postprocess([str(tmp_path)], ranks=2, timeout=120)
    assert result.returncode != 0
    assert "PostprocessError" in result.stderr  # rank 1 was told, instead of waiting


@pytest.mark.mpi
def test_run_on_root_raises_on_every_rank():
    comm = MPI.COMM_WORLD

    def fails():
        raise ValueError("broken on rank 0")

    with pytest.raises((ValueError, PostprocessError), match="broken on rank 0"):
        run_on_root(comm, fails)
    assert run_on_root(comm, lambda: 42) == (42 if comm.rank == 0 else None)


@pytest.mark.mpi
def test_run_spread_shares_work_and_failures():
    comm = MPI.COMM_WORLD
    works = [lambda k=k: (k, comm.rank) for k in range(3)]
    done = run_spread(comm, works)
    if comm.rank == 0:
        assert done == [(k, k % comm.size) for k in range(3)]
    else:
        assert done is None

    def fails_on_last():
        raise ValueError(f"broken on rank {comm.rank}")

    last = comm.size - 1
    with pytest.raises((ValueError, PostprocessError), match=f"broken on rank {last}"):
        run_spread(comm, [lambda: 1] * last + [fails_on_last])


# ---------------------------------------------------------------------------------------------
# 3D


def test_figures_3d(nifti_run):
    out, _, written = nifti_run
    for name in FIGURES + ["surfaces.png"]:
        assert_picture(str(out / name))
        assert str(out / name) in written


def test_average_surface_closed_with_the_mask_volume(nifti_run):
    import meshio

    out, _, _ = nifti_run
    with open(out / "surfaces.json") as f:
        summary = json.load(f)
    assert summary["units"] == "mm"
    volumes = []
    for ext in ("stl", "ply", "vtu"):
        mesh = meshio.read(out / f"average_surface.{ext}")
        triangles = mesh.cells_dict["triangle"]
        counts = edge_counts(triangles)
        assert np.all(counts == 2), f"{ext}: {np.sum(counts != 2)} edges not shared by two"
        volumes.append(surfaces.enclosed_volume(mesh.points, triangles))
    assert np.allclose(volumes, volumes[0], rtol=1e-5)
    # outward normals, and the volume of the mask's nodes above 1/2 (all in mm^3)
    assert volumes[0] > 0
    assert volumes[0] == pytest.approx(summary["average"]["average_mask_above_half"], rel=0.1)
    assert volumes[0] == pytest.approx(summary["average"]["average_mask_integral"], rel=0.15)
    # and about the object's own volume (both inputs hold the same object)
    step = 0.5  # mm, on a box around the object
    axes = [np.arange(lo, hi, step) + step / 2 for lo, hi in ((-6, 27), (-16, 7), (11, 31))]
    world = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    assert volumes[0] == pytest.approx(np.sum(nifti_inside(world)) * step**3, rel=0.1)


def test_input_surfaces_near_the_average_for_identical_inputs(nifti_run):
    import meshio

    out, _, _ = nifti_run
    with h5py.File(out / "average.h5", "r") as f:
        node = float(f.attrs["spacing"][0]) * float(np.linalg.det(f.attrs["frame_matrix_0"])
                                                    ** (1 / 3))
    for i in range(2):
        mesh = meshio.read(out / f"input_{i}_surface.vtu")
        assert np.all(edge_counts(mesh.cells_dict["triangle"]) == 2)
        distance = mesh.point_data["distance"]
        assert distance.shape == (mesh.points.shape[0],)
        assert np.all(np.isfinite(distance))
        # the same object: its image lies on the average surface, to a fraction of a node
        assert np.mean(np.abs(distance)) < 0.2 * node, (np.mean(np.abs(distance)), node)
        assert np.max(np.abs(distance)) < 1.0 * node


def test_nifti_round_trip_keeps_the_physical_centroid(nifti_run):
    import nibabel as nib

    out, paths, _ = nifti_run
    source = nib.load(paths[0])
    canonical = nib.as_closest_canonical(source)
    expected = nifti.physical_centroid(np.asanyarray(source.dataobj), source.affine)
    for name in ("average_mask", "deformed_mask_0", "deformed_mask_1"):
        img = nib.load(out / f"{name}.nii.gz")
        data = np.asanyarray(img.dataobj)
        assert data.dtype == np.uint8 and set(np.unique(data)) <= {0, 1}
        assert data.shape == canonical.shape
        assert np.allclose(img.affine, canonical.affine)
        assert img.header.get_xyzt_units()[0] == "mm"
        centroid = nifti.physical_centroid(data, img.affine)
        # 2.2 mm per node of the 33^3 grid: the centroid agrees to a small part of it
        assert np.linalg.norm(centroid - expected) < 0.3, (name, centroid, expected)
        assert 0.9 < data.sum() / np.sum(np.asanyarray(source.dataobj) > 0) < 1.1
    prob = nib.load(out / "average_mask_prob.nii.gz")
    values = np.asanyarray(prob.dataobj)
    assert values.dtype == np.float32 and 0.0 <= values.min() and values.max() <= 1.0


def test_input_frames_3d(nifti_run):
    import nibabel as nib

    out, paths, _ = nifti_run
    for i, path in enumerate(paths):
        canonical = nib.as_closest_canonical(nib.load(path))
        with h5py.File(out / f"input_frame_{i}.h5", "r") as f:
            own = f[f"mask_{i}"][()]
            assert np.allclose(f.attrs["affine"], canonical.affine)
        original = np.asanyarray(canonical.dataobj).T > 0  # to C order (k, j, i)
        assert own.shape == original.shape
        iou = np.sum((own > 0.5) & original) / np.sum((own > 0.5) | original)
        assert iou > 0.85, (i, iou)


# ---------------------------------------------------------------------------------------------
# Units on synthetic fields


def ball_field(n: int, radius: float, centre=(0.5, 0.5, 0.5)) -> np.ndarray:
    """A smooth indicator of a ball on the n^3 nodes of Omega, C order, 1/2 on the sphere."""
    x = np.linspace(0.0, 1.0, n)
    z, y, xx = np.meshgrid(x, x, x, indexing="ij")
    r = np.sqrt((xx - centre[0]) ** 2 + (y - centre[1]) ** 2 + (z - centre[2]) ** 2)
    return 0.5 - 0.5 * np.tanh((r - radius) / (1.5 / (n - 1)))


def test_marching_surface_of_a_ball_and_its_signed_distance():
    n, radius = 49, 0.3
    h = 1.0 / (n - 1)
    field = ball_field(n, radius, centre=(0.48, 0.5, 0.53))
    points, faces = surfaces.marching_surface(field, h)
    assert np.all(edge_counts(faces) == 2)
    assert surfaces.enclosed_volume(points, faces) == pytest.approx(4 / 3 * np.pi * radius**3,
                                                                   rel=0.02)
    centre = np.array([0.48, 0.5, 0.53])
    assert np.allclose(np.linalg.norm(points - centre, axis=1), radius, atol=0.1 * h)
    rng = np.random.default_rng(3)
    direction = rng.normal(size=(400, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    depth = rng.uniform(-0.2, 0.15, size=400)
    queries = centre + (radius + depth)[:, None] * direction
    distance = surfaces.signed_distance(queries, points, faces, field, h)
    assert np.allclose(distance, depth, atol=0.1 * h)


def test_marching_surface_touching_the_boundary_is_closed():
    n = 17
    field = np.zeros((n, n, n))
    field[:, 4:12, 5:10] = 1.0  # a bar through the whole z range
    points, faces = surfaces.marching_surface(field, 1.0 / (n - 1))
    assert np.all(edge_counts(faces) == 2)
    assert surfaces.marching_surface(np.zeros((n, n, n)), 1.0 / (n - 1)) is None


@pytest.mark.parametrize("angle", [0.0, 30.0])  # axis-aligned (axis by axis) and rotated
@pytest.mark.parametrize("dim", [2, 3])
def test_omega_to_raster_is_exact_for_linear_fields(dim, angle):
    n = 33
    h = 1.0 / (n - 1)
    x = np.linspace(0.0, 1.0, n)
    grids = np.meshgrid(*([x] * dim), indexing="ij")  # x, y, z order
    slope = np.array([0.3, -0.2, 0.5][:dim])
    field = (0.1 + sum(s * g for s, g in zip(slope, grids))).T  # to C order
    t = np.radians(angle)
    rotation = np.eye(dim)
    if angle:
        rotation[:2, :2] = [[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]
    frame = Frame(40.0 * rotation, np.arange(1.0, dim + 1.0), "mm")
    affine = np.eye(dim + 1)
    affine[:dim, :dim] = np.diag([1.5, -0.8, 1.2][:dim])
    affine[:dim, dim] = frame.offset + frame.matrix @ np.full(dim, 0.5)  # the centre of Omega
    shape = (7, 9, 11)[:dim]
    values = nifti.omega_to_raster(field, h, frame, shape, affine, cval=-1.0)
    index = np.stack(np.meshgrid(*[np.arange(s) for s in shape[::-1]], indexing="ij"), -1)
    world = index @ affine[:dim, :dim].T + affine[:dim, dim]
    omega = np.linalg.solve(frame.matrix, (world - frame.offset).reshape(-1, dim).T).T
    expected = (0.1 + omega @ slope).reshape(index.shape[:-1]).T
    assert values.shape == shape and values.dtype == np.float32
    assert np.allclose(values, expected, atol=1e-5)


@pytest.mark.parametrize("angle", [0.0, 20.0])
@pytest.mark.parametrize("dim", [2, 3])
def test_fields_on_a_raster_larger_than_omega_are_computed_on_its_block(dim, angle):
    """A raster that extends far beyond Omega (a kidney in a whole CT): the block Omega
    covers holds every voxel where the field differs from its value outside, and the field
    computed on the block alone is the one computed on the whole raster; axis-aligned, the
    axis-by-axis interpolation is scipy's, edges included."""
    n = 17
    rng = np.random.default_rng(dim)
    field = rng.random((n,) * dim)
    t = np.radians(angle)
    rotation = np.eye(dim)
    rotation[:2, :2] = [[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]
    frame = Frame(30.0 * rotation, np.full(dim, 50.0), "mm")
    affine = np.eye(dim + 1)
    affine[:dim, :dim] = np.diag([0.8, -0.9, 2.5][:dim])
    affine[1, dim] = 160.0  # the y axis flipped: index 0 at the top
    shape = (40, 200, 150)[-dim:]
    whole = nifti.omega_to_raster(field, 1.0 / (n - 1), frame, shape, affine, cval=-1.0)
    block = nifti.omega_block(frame, shape, affine)
    inside = np.zeros(shape, bool)
    inside[block] = True
    assert np.all(whole[~inside] == -1.0) and np.any(whole[inside] != -1.0)
    assert inside.sum() < 0.5 * inside.size  # the point: a small part of the raster
    assert np.array_equal(nifti.on_raster(field, 1.0 / (n - 1), frame, shape, affine, -1.0),
                          whole)
    if angle == 0.0:
        from scipy import ndimage

        reverse = np.eye(dim)[::-1]
        linear = np.linalg.solve(frame.matrix, affine[:dim, :dim]) * (n - 1)
        shift = np.linalg.solve(frame.matrix, affine[:dim, dim] - frame.offset) * (n - 1)
        scipy = ndimage.affine_transform(field, reverse @ linear @ reverse, reverse @ shift,
                                         output_shape=shape, order=1, mode="constant",
                                         cval=-1.0, prefilter=False)
        assert np.allclose(whole, scipy, atol=1e-6)


def test_isometry_range():
    values = [np.array([0.95, 1.0, 1.02, 1.04] * 50), np.array([np.nan, np.inf, 1.0])]
    lo, hi = isometry_range(values, 1.0)
    assert lo < 0.96 and hi > 1.04 and lo + hi == pytest.approx(2.0)
    assert isometry_range(values, np.sqrt(2), (0.97, 1.03)) == pytest.approx(
        (0.97 * np.sqrt(2), 1.03 * np.sqrt(2)))
    lo, hi = isometry_range([np.ones(10)], 1.0)  # a constant field still has a range
    assert lo < 1.0 < hi


def _raster_centroid(mask: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Physical centroid of a C-order raster mask whose index (x, y[, z]) sits at
    affine @ (index, 1)."""
    d = mask.ndim
    index = np.argwhere(mask)[:, ::-1].mean(axis=0)
    return affine[:d, :d] @ index + affine[:d, d]


def _placed_centroid(shape) -> np.ndarray:
    """Physical centroid of a returned mask, through its frame."""
    omega = np.argwhere(shape.mask)[:, ::-1] * shape.spacing + shape.origin
    return shape.frame.to_physical(omega).mean(axis=0)


def test_readers_record_the_input_raster(tmp_path):
    """input_shape and input_affine describe the input's own raster: the object's centroid
    on it, mapped by input_affine, is where the placed mask's frame puts the object."""
    import nibabel as nib
    from PIL import Image

    from petscavg.inputs.readers import read_shapes

    image = image_masks()[0]
    Image.fromarray((image * 255).astype(np.uint8)).save(tmp_path / "blob.png")
    volume = np.zeros((12, 10, 8), dtype=np.uint8)  # C order (z, y, x)
    volume[3:9, 2:7, 2:6] = 1
    volume[3:5, 2:4, 2:4] = 0  # no symmetry: a flipped axis moves the centroid
    np.save(tmp_path / "box.npy", volume)
    affine = np.diag([-2.0, 1.5, 3.0, 1.0])
    affine[:3, 3] = [5.0, -4.0, 2.0]
    nib.save(nib.Nifti1Image(volume.T.copy(), affine), tmp_path / "box.nii.gz")  # (i, j, k)
    png, = read_shapes([str(tmp_path / "blob.png")], resolution=33)
    npy, = read_shapes([str(tmp_path / "box.npy")], resolution=33)
    nii, = read_shapes([str(tmp_path / "box.nii.gz")], resolution=33)
    canonical = nib.as_closest_canonical(nib.load(tmp_path / "box.nii.gz"))
    assert png.input_shape == image.shape and npy.input_shape == volume.shape
    assert nii.input_shape == canonical.shape[::-1]
    assert np.allclose(nii.input_affine, canonical.affine)
    assert np.all(np.diag(nii.input_affine)[:3] > 0)  # RAS+: the flipped x axis is undone
    own = np.asanyarray(canonical.dataobj).T > 0  # C order (k, j, i)
    for shape, raster in ((png, image), (npy, volume > 0), (nii, own)):
        assert raster.shape == shape.input_shape
        expected = _raster_centroid(raster, shape.input_affine)
        node = shape.spacing * abs(np.linalg.det(shape.frame.matrix)) ** (1.0 / shape.dim)
        error = np.linalg.norm(_placed_centroid(shape) - expected)
        assert error < 0.25 * node, (shape.name, error, node)


def test_figures_when_the_working_folder_holds_a_folder_named_cal(tmp_path):
    """matplotlib's default mathtext fontset hands "cal" (for \\mathcal) to FreeType as a file
    name; with a folder of that name in the working directory the energy figure failed."""
    (tmp_path / "cal").mkdir()
    result = run_cli(["-level", "4", "-coarse_level", "3", "-max_it", "3", "-outdir", "out"],
                     cwd=str(tmp_path), timeout=300)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "out" / "energy.png").exists()
