"""Ambrosio-Tortorelli segmentation of grey inputs (4.1): kernels, derivatives, exact half-steps,
monotone energy, the edge of a blurred noisy disc, partition independence and the grey reader.

Images are generated (a disc or an ellipse, blurred by a Gaussian, with seeded noise); fields on
a level are evaluated at the owned nodes' coordinates or gathered in natural order, so every
test marked ``mpi`` gives the same numbers on any number of ranks.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from petsc4py import PETSc
from PIL import Image
from scipy import ndimage

from petscavg.errors import UserError
from petscavg.grid.level import create_hierarchy
from petscavg.kernels.fem import cell_values
from petscavg.kernels.fem import gradient_norm2, weighted_stencil
from petscavg.model.phasefields import destroy_all, input_fields
from petscavg.inputs.readers import read_shapes
from petscavg.inputs.grey import GreyShape
from petscavg.inputs.shapes import MaskShape
from petscavg.options import Parameters, read_parameters
from petscavg.solvers.segmentation import Segmentation, segmented_fields

DEFAULTS = Parameters().segmentation()

RADIUS = 0.3
CENTRE = np.array([0.5, 0.5])


# ---------------------------------------------------------------------------------------------
# helpers


def make_level(dim: int, level: int, comm=None):
    return create_hierarchy(comm or PETSc.COMM_WORLD, dim, level, level)[0]


def disc_raster(n: int, blur: float = 1.5 / 128, noise: float = 0.1, seed: int = 0,
                radius: float = RADIUS) -> np.ndarray:
    """A disc (1 inside, 0 outside) on n x n nodes of Omega, blurred (sigma ``blur`` in
    Omega units) and with Gaussian noise of standard deviation ``noise``."""
    x = np.linspace(0.0, 1.0, n)
    xx, yy = np.meshgrid(x, x)  # (y, x) order
    image = (np.hypot(xx - CENTRE[0], yy - CENTRE[1]) <= radius).astype(float)
    image = ndimage.gaussian_filter(image, blur * (n - 1))
    return image + noise * np.random.default_rng(seed).standard_normal(image.shape)


def disc_shape(n: int, **kw) -> GreyShape:
    grey = disc_raster(n, **kw)
    return GreyShape(name="disc", mask=grey > 0.5, origin=np.zeros(2), spacing=1.0 / (n - 1),
                     grey=grey)


def image_vector(lev, shape: GreyShape) -> PETSc.Vec:
    u0 = lev.da.createGlobalVec()
    u0.setArray(shape.grey_values(lev.node_coordinates(), lev.h))
    return u0


def smooth_field(lev, k, offset=0.5, amplitude=0.4) -> PETSc.Vec:
    x = lev.node_coordinates()
    vec = lev.da.createGlobalVec()
    vec.setArray(offset + amplitude * np.cos(np.pi * (x @ np.asarray(k[:lev.dim]))))
    return vec


def gather(lev, vec: PETSc.Vec) -> np.ndarray:
    """The whole field in natural order, C-order (y, x) / (z, y, x) array, on every rank."""
    natural = lev.da.createNaturalVec()
    lev.da.globalToNatural(vec, natural)
    scatter, full = PETSc.Scatter.toAll(natural)
    scatter.scatter(natural, full, PETSc.InsertMode.INSERT, PETSc.ScatterMode.FORWARD)
    out = full.getArray(readonly=True).copy().reshape((lev.n,) * lev.dim)
    for obj in (natural, scatter, full):
        obj.destroy()
    return out


def allsum(lev, value: float) -> float:
    return lev.comm.tompi4py().allreduce(float(value))


# ---------------------------------------------------------------------------------------------
# kernels


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_weighted_matrices_are_the_quadrature(dim):
    """M[m] and L[s] from ``weighted_stencil``: constant weights give Level.mass()/stiffness();
    variable weights give v^T M[m] v = sum_q w_q m_q v_q^2 and u^T L[s] u =
    sum_q w_q s_q |grad u_q|^2 (the Gauss rule the energy uses)."""
    lev = make_level(dim, 4 if dim == 2 else 3)
    lo = np.array([s for s, _ in lev.ranges])
    shape = np.array(lev.cell_shape) + 1

    def assemble(mass_weight, stiff_weight):
        mat = lev.da.createMat()
        stencil = weighted_stencil(mass_weight, stiff_weight, lev.wq, lev.N, lev.dN,
                                   lev.cell_index, lo, shape)
        lev.add_stencil(mat, lo, shape, stencil)
        mat.assemble()
        return mat

    for mw, sw, ref in ((1.0, 0.0, lev.mass()), (0.0, 1.0, lev.stiffness())):
        mat = assemble(mw, sw)
        mat.axpy(-1.0, ref)
        diff, size = mat.norm(PETSc.NormType.FROBENIUS), ref.norm(PETSc.NormType.FROBENIUS)
        mat.destroy()
        assert diff <= 1e-13 * size, (diff, size)

    xq = lev.x0[:, None, :] + lev.xq[None, :, :]  # Gauss points (ncell, nq, d)
    m = 1.5 + np.sin(3.0 * xq[..., 0]) * np.cos(5.0 * xq[..., 1])
    s = 2.0 + np.cos(4.0 * xq[..., 1] + xq[..., 0])
    mass, stiff = assemble(m, 0.0), assemble(0.0, s)
    v = smooth_field(lev, (1, 2, 3))
    u = smooth_field(lev, (3, 1, 2))
    work = v.duplicate()
    mass.mult(v, work)
    vmv = v.dot(work)
    stiff.mult(u, work)
    ulu = u.dot(work)
    vq = cell_values(lev.ghosted(v), lev.corner, lev.N)
    gq = gradient_norm2(lev.ghosted(u), lev.corner, lev.dN)
    vmv_q = allsum(lev, np.sum(lev.wq * m * vq**2))
    ulu_q = allsum(lev, np.sum(lev.wq * s * gq))
    print(f"\n{dim}D: v'M[m]v {vmv:.15e} quadrature {vmv_q:.15e}; "
          f"u'L[s]u {ulu:.15e} quadrature {ulu_q:.15e}")
    assert vmv == pytest.approx(vmv_q, rel=1e-12)
    assert ulu == pytest.approx(ulu_q, rel=1e-12)
    for obj in (mass, stiff, v, u, work):
        obj.destroy()
    lev.destroy()


def test_gradient_norm2_of_a_linear_field():
    """|grad f|^2 is exact for a linear f at every Gauss point (serial kernel test)."""
    lev = make_level(2, 3, PETSc.COMM_SELF)
    x = lev.node_coordinates()
    f = lev.da.createGlobalVec()
    f.setArray(2.0 * x[:, 0] - 3.0 * x[:, 1])
    g = gradient_norm2(lev.ghosted(f), lev.corner, lev.dN)
    assert np.allclose(g, 13.0, rtol=1e-13)
    f.destroy()
    lev.destroy()


# ---------------------------------------------------------------------------------------------
# derivatives and exact half-steps


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_taylor_gradients(dim):
    """E(x + t z) - E(x) - t <grad E, z> = O(t^2) for the u- and the v-derivative of (4.1)."""
    lev = make_level(dim, 5 if dim == 2 else 3)
    u0 = smooth_field(lev, (2, 1, 1))
    u = smooth_field(lev, (1, 3, 2), offset=0.4)
    v = smooth_field(lev, (2, 2, 1), offset=0.6, amplitude=0.3)
    params = dataclasses.replace(DEFAULTS, k=1e-3)
    with Segmentation(lev, lev.h, params) as seg:
        rng = np.random.default_rng(1)
        grad = u.duplicate()
        for which in ("u", "v"):
            z = u.duplicate()
            # a smooth random direction: the same on any partition
            z.setArray(sum(c * np.sin(np.pi * (lev.node_coordinates() @ rng.integers(1, 4, dim)))
                           for c in rng.standard_normal(3)))
            if which == "u":
                seg.gradient_u(u, v, u0, grad)
            else:
                seg.gradient_v(u, v, grad)
            slope = grad.dot(z)
            e0 = seg.energy(u, v, u0)
            ts = 10.0 ** -np.arange(1.0, 4.0)
            rem = []
            for t in ts:
                x = (u if which == "u" else v).copy()
                x.axpy(t, z)
                e = seg.energy(x, v, u0) if which == "u" else seg.energy(u, x, u0)
                rem.append(abs(e - e0 - t * slope))
                x.destroy()
            order = np.polyfit(np.log(ts), np.log(rem), 1)[0]
            print(f"\n{dim}D d/d{which}: remainders {['%.3e' % r for r in rem]} order {order:.3f}")
            assert order == pytest.approx(2.0, abs=0.05)
            z.destroy()
        grad.destroy()
    for obj in (u0, u, v):
        obj.destroy()
    lev.destroy()


def _directional(seg, energy, x: PETSc.Vec, seed: int, trials: int = 3):
    """(slope, curvature) of the quadratic energy(x + t z) along smooth random z."""
    lev = seg.level
    rng = np.random.default_rng(seed)
    e0 = energy(x)
    out = []
    for _ in range(trials):
        z = x.duplicate()
        z.setArray(sum(c * np.cos(np.pi * (lev.node_coordinates() @ rng.integers(1, 6, lev.dim)))
                       for c in rng.standard_normal(3)))
        t = 1e-2
        plus, minus = x.copy(), x.copy()
        plus.axpy(t, z)
        minus.axpy(-t, z)
        ep, em = energy(plus), energy(minus)
        out.append(((ep - em) / (2 * t), (ep + em - 2 * e0) / t**2))
        for obj in (z, plus, minus):
            obj.destroy()
    return out


@pytest.mark.mpi
def test_half_steps_are_exact_minimisers():
    """After solve_u the u-derivative of E_AT vanishes in every direction, after solve_v the
    v-derivative (both are checked by central differences of the energy, which is integrated
    independently of the assembled systems)."""
    lev = make_level(2, 6)
    shape = disc_shape(lev.n)
    u0 = image_vector(lev, shape)
    u = u0.copy()
    v = u0.duplicate()
    v.set(1.0)
    with Segmentation(lev, lev.h, DEFAULTS) as seg:
        for step in range(2):  # two alternations: the second starts from edges already found
            for which in ("u", "v"):
                if which == "u":
                    seg.solve_u(u0, v, u)
                    pairs = _directional(seg, lambda x: seg.energy(x, v, u0), u, seed=step)
                else:
                    seg.solve_v(u, v)
                    pairs = _directional(seg, lambda x: seg.energy(u, x, u0), v, seed=step + 7)
                print(f"\nalternation {step + 1}, {which}-step: (slope, curvature) "
                      + ", ".join(f"({s:.2e}, {c:.2e})" for s, c in pairs))
                for slope, curvature in pairs:
                    assert curvature > 0
                    assert abs(slope) < 1e-7 * curvature, (which, slope, curvature)
    for obj in (u0, u, v):
        obj.destroy()
    lev.destroy()


@pytest.mark.mpi
def test_energy_decreases_monotonically():
    """E_AT after every half-step never increases, and the alternation stops on its own."""
    lev = make_level(2, 6)
    u0 = image_vector(lev, disc_shape(lev.n))
    with Segmentation(lev, lev.h, dataclasses.replace(DEFAULTS, iterations=30)) as seg:
        u, v = seg.run(u0)
        energies = np.array(seg.energies)
        print("\nE_AT:", " ".join(f"{e:.8e}" for e in energies))
        print("max|dv|:", " ".join(f"{c:.1e}" for c in seg.changes))
        assert np.all(np.diff(energies) <= 1e-12 * energies[:-1])
        assert energies[-1] < 0.5 * energies[0]
        assert seg.changes[-1] < seg.params.tol and seg.alternations < 30
    for obj in (u0, u, v):
        obj.destroy()
    lev.destroy()


# ---------------------------------------------------------------------------------------------
# the result


@pytest.mark.mpi
def test_disc_edge_phase_field():
    """A blurred noisy disc: v is smallest on the disc's edge (within 2h along 64 rays), about 0
    there, above 0.9 at distance >= 8h from it; chi is 1 inside and 0 outside."""
    lev = make_level(2, 6)
    h = lev.h
    shape = disc_shape(129)  # a finer raster than the level: u0 is anti-aliased onto it
    v, chi = segmented_fields(lev, shape, lev.h, DEFAULTS)
    va, ca = gather(lev, v), gather(lev, chi)
    x = np.linspace(0.0, 1.0, lev.n)
    xx, yy = np.meshgrid(x, x)
    r = np.hypot(xx - CENTRE[0], yy - CENTRE[1])
    angles = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    radii = np.linspace(RADIUS - 0.15, RADIUS + 0.15, 601)
    points = CENTRE + radii[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], 1)[:, None]
    along = ndimage.map_coordinates(va, [points[..., 1].ravel() / h, points[..., 0].ravel() / h],
                                    order=1).reshape(points.shape[:2])
    error = np.abs(radii[np.argmin(along, axis=1)] - RADIUS)
    far = np.abs(r - RADIUS) >= 8 * h
    print(f"\nmin v {va.min():.4f}, max |r_min - R| {error.max() / h:.2f} h, "
          f"min v at >= 8h {va[far].min():.4f}, chi inside {ca[r < RADIUS - 4 * h].min():.4f}, "
          f"outside {ca[r > RADIUS + 4 * h].max():.2e}")
    assert va.min() < 0.05
    assert error.max() <= 2 * h
    assert va[far].min() > 0.9
    assert ca[r < RADIUS - 4 * h].min() > 0.99
    assert ca[r > RADIUS + 4 * h].max() < 0.01
    destroy_all([v, chi])
    lev.destroy()


@pytest.mark.mpi
def test_same_result_on_any_partition():
    """The segmentation on the world communicator (partitioned) equals the serial one on each
    rank: energies, norms and alternation counts to 1e-8."""
    if PETSc.COMM_WORLD.getSize() == 1:
        pytest.skip("one rank: the world communicator is not partitioned (the MPI pass runs it)")
    shape = disc_shape(65)
    results = []
    for comm in (PETSc.COMM_WORLD, PETSc.COMM_SELF):
        lev = make_level(2, 6, comm)
        u0 = image_vector(lev, shape)
        with Segmentation(lev, lev.h, DEFAULTS) as seg:
            u, v = seg.run(u0)
            results.append(dict(energies=np.array(seg.energies), alternations=seg.alternations,
                                u=(u.norm(PETSc.NormType.NORM_1), u.norm()),
                                v=(v.norm(PETSc.NormType.NORM_1), v.norm(),
                                   v.min()[1])))
        for obj in (u0, u, v):
            obj.destroy()
        lev.destroy()
    world, serial = results
    print(f"\n{PETSc.COMM_WORLD.getSize()} ranks: E_AT {world['energies'][-1]:.12e} "
          f"(serial {serial['energies'][-1]:.12e}), |v|_1 {world['v'][0]:.12e} "
          f"(serial {serial['v'][0]:.12e}), {world['alternations']} alternations")
    assert world["alternations"] == serial["alternations"]
    np.testing.assert_allclose(world["energies"], serial["energies"], rtol=1e-8)
    np.testing.assert_allclose(world["u"], serial["u"], rtol=1e-8)
    np.testing.assert_allclose(world["v"], serial["v"], rtol=1e-8, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# grey input


def _write_ellipse(path, dark_object: bool = False, seed: int = 3):
    rows, cols = np.indices((90, 120))
    inside = ((cols - 62) / 38.0) ** 2 + ((rows - 44) / 24.0) ** 2 <= 1.0
    image = ndimage.gaussian_filter(inside.astype(float), 2.0)
    image = image + 0.05 * np.random.default_rng(seed).standard_normal(image.shape)
    if dark_object:
        image = 1.0 - image
    Image.fromarray(np.clip(40 + 170 * image, 0, 255).astype(np.uint8)).save(path)


def test_read_shapes_grey(tmp_path):
    """read_shapes(grey=True) gives a GreyShape: same mask as the thresholding reader, grey
    values about 1 in the object and 0 outside (also for a dark object), a working signed
    distance, and an Ambrosio-Tortorelli edge on a level that follows the ellipse."""
    path = str(tmp_path / "ellipse.png")
    dark = str(tmp_path / "dark.png")
    _write_ellipse(path)
    _write_ellipse(dark, dark_object=True)
    grey, = read_shapes([path], resolution=65, grey=True)
    plain, = read_shapes([path], resolution=65)
    assert isinstance(grey, GreyShape) and type(plain) is MaskShape
    assert np.array_equal(grey.mask, plain.mask)
    assert grey.grey.shape == grey.mask.shape
    inverted, = read_shapes([dark], resolution=65, grey=True)
    for s in (grey, inverted):
        assert s.grey[s.mask].mean() > 0.8 and s.grey[~s.mask].mean() < 0.2
        assert 0.0 < s.threshold < 1.0
    pts = np.array([[0.5, 0.5], [0.01, 0.01]])
    np.testing.assert_allclose(grey.signed_distance(pts), plain.signed_distance(pts))

    lev = make_level(2, 6, PETSc.COMM_SELF)
    v, chi = segmented_fields(lev, grey, lev.h, DEFAULTS)
    sdf = grey.signed_distance(lev.node_coordinates())
    va, ca = v.getArray(), chi.getArray()
    far = np.abs(sdf) > 8 * lev.h
    print(f"\nellipse: min v {va.min():.3f}, v at |sdf| > 8h {va[far].min():.3f}, "
          f"chi agrees with the mask at {np.mean((ca > 0.5) == (sdf < 0)):.4f} of the nodes")
    assert va.min() < 0.1 and va[far].min() > 0.9
    assert np.mean((ca > 0.5) == (sdf < 0)) > 0.99
    destroy_all([v, chi])
    lev.destroy()


def _max_difference(a: PETSc.Vec, b: PETSc.Vec) -> float:
    diff = a.copy()
    diff.axpy(-1.0, b)
    value = diff.norm(PETSc.NormType.INFINITY)
    diff.destroy()
    return value


@pytest.mark.mpi
def test_input_fields_segments_grey_shapes_only():
    """input_fields hands a GreyShape to the segmentation callback and a MaskShape to the
    profiles of its signed distance: for a blurred disc the grey fields are those of
    segmented_fields and differ from the thresholded mask's; without a callback a grey shape
    is an error."""
    lev = make_level(2, 5)
    grey = disc_shape(129, blur=4.0 / 128, noise=0.05)
    mask = MaskShape(name="thresholded", mask=grey.mask, origin=grey.origin,
                     spacing=grey.spacing)
    calls = []

    def segment(level, shape, eps):
        calls.append(shape.name)
        return segmented_fields(level, shape, eps, DEFAULTS)

    (v_grey, v_mask), (chi_grey, chi_mask) = input_fields(lev, [grey, mask], lev.h, segment)
    assert calls == ["disc"]  # the mask is not segmented
    v_ref, chi_ref = segmented_fields(lev, grey, lev.h, DEFAULTS)
    (v_plain,), (chi_plain,) = input_fields(lev, [mask], lev.h)
    assert _max_difference(v_grey, v_ref) < 1e-12
    assert _max_difference(chi_grey, chi_ref) < 1e-12
    assert _max_difference(v_mask, v_plain) == 0.0
    assert _max_difference(chi_mask, chi_plain) == 0.0
    # the blurred edge: the segmentation's v and chi are not the thresholded mask's profiles
    dv, dchi = _max_difference(v_grey, v_plain), _max_difference(chi_grey, chi_plain)
    print(f"\nmax |v_grey - v_mask| {dv:.3f}, max |chi_grey - chi_mask| {dchi:.3f}")
    assert dv > 0.1 and dchi > 0.1
    with pytest.raises(ValueError, match="disc: a grey input needs a segmentation"):
        input_fields(lev, [grey], lev.h)
    destroy_all([v_grey, v_mask, chi_grey, chi_mask, v_ref, chi_ref, v_plain, chi_plain])
    lev.destroy()


def test_segmentation_options():
    """Every -seg_* option reaches the segmentation's parameters; nonsense is a UserError."""
    given = {"seg_alpha": 3.5e9, "seg_beta": 2.5e5, "seg_nu": 7.25e6, "seg_k": 1.5e-3,
             "seg_iterations": 3, "seg_tol": 2.5e-4}
    opts = PETSc.Options()
    for name, value in given.items():
        opts[name] = str(value)
    params = read_parameters().segmentation()
    assert params.as_dict() == {name[len("seg_"):]: value for name, value in given.items()}
    assert isinstance(params.iterations, int)
    opts["seg_nu"] = "-1"
    with pytest.raises(UserError, match="seg_nu"):
        read_parameters().validate()
