"""The deformation descent's safety and stopping test: folds seen at the cell corners, levels
that say whether and why they stopped, and the same result on 1 and 2 ranks."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from problems import run_cli, small_problem

GAUSS = 0.5 - 0.5 / np.sqrt(3.0)  # the Gauss point nearest a cell's lower corner, reference


def _push_node(lev, node, shift):
    """A displacement that moves the grid node at ``node`` by ``shift`` (units of Omega)."""
    u = lev.dav.createGlobalVec()
    u.set(0.0)
    arr = u.getArray().reshape(-1, lev.dim)
    arr[np.all(np.abs(lev.node_coordinates() - node) < 1e-12, axis=1)] = shift
    return u


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_a_fold_is_remembered_and_checked_first(dim):
    """After an evaluation that folds, the cells that folded are checked first: the next
    folding trial is infinite energy again (its min det is the folding corner's), and a trial
    that does not fold there gets the same energy as a fresh evaluation."""
    problem, lev, _ = small_problem(dim=dim, level=4 if dim == 2 else 3)
    fresh, _, _ = small_problem(dim=dim, level=4 if dim == 2 else 3)
    V = lev.da.createGlobalVec()
    V.set(1.0)
    node, axis = np.full(dim, 0.5), np.eye(dim)[0]
    folds = [_push_node(lev, node, t * lev.h * axis) for t in (1.2, 1.1)]
    fine = _push_node(lev, node, 0.5 * lev.h * axis)
    try:
        assert problem.shape_energy(0, folds[0], V).elastic == np.inf
        remembered = lev.comm.tompi4py().allreduce(problem._folded[0].size)
        assert remembered > 0
        again = problem.shape_energy(0, folds[1], V)
        assert again.elastic == np.inf
        assert again.min_det == pytest.approx(-0.1, abs=1e-12)
        ok = problem.shape_energy(0, fine, V)
        expected = fresh.shape_energy(0, fine, V)
        assert np.isfinite(ok.elastic)
        assert (ok.elastic, ok.mismatch, ok.min_det) == (
            expected.elastic, expected.mismatch, expected.min_det)
    finally:
        for vec in (*folds, fine, V):
            vec.destroy()
        problem.destroy()
        fresh.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("t", [0.9, 1.05, 1.2])
def test_folds_at_cell_corners_are_infinite_energy(t):
    """Pushing one node by t h along x gives det D Phi = 1 - t (1 - eta) on the cells to its
    right: 1 - t at their lower corners, 1 - (1 - GAUSS) t > 0 at every Gauss point for
    t < 1.268.  For 1 < t < 1.268 only the corners see the fold, and the energy must be
    infinite; min det is the corner value 1 - t."""
    problem, lev, _ = small_problem(dim=2, level=4)
    V = lev.da.createGlobalVec()
    V.set(1.0)
    u = _push_node(lev, np.array([0.5, 0.5]), np.array([t * lev.h, 0.0]))
    assert 1.0 - (1.0 - GAUSS) * t > 0  # the Gauss points alone see no fold
    terms = problem.shape_energy(0, u, V)
    assert terms.min_det == pytest.approx(1.0 - t, abs=1e-12)
    if t > 1.0:
        assert terms.elastic == np.inf and problem.objective(0, terms) == np.inf
    else:
        assert np.isfinite(terms.elastic) and terms.elastic > 0
    for vec in (u, V):
        vec.destroy()
    problem.destroy()
    lev.destroy()


@pytest.mark.mpi
def test_the_energy_repels_a_corner_from_folding():
    """The volume term is also integrated at the cell corners: pressing a corner towards
    det 0 (t -> 1 in the test above, the Gauss points still at det > 0.2) makes the energy
    grow like det^-2 instead of staying flat until the barrier."""
    problem, lev, _ = small_problem(dim=2, level=4)
    V = lev.da.createGlobalVec()
    V.set(1.0)
    energies = []
    for t in (0.9, 0.99, 0.999):
        u = _push_node(lev, np.array([0.5, 0.5]), np.array([t * lev.h, 0.0]))
        energies.append(problem.shape_energy(0, u, V).elastic)
        u.destroy()
    assert energies[1] > 10 * energies[0] and energies[2] > 10 * energies[1], energies
    V.destroy()
    problem.destroy()
    lev.destroy()


SMALL = ["-level", "5", "-coarse_level", "4", "-figures", "0"]


def _summary(out):
    with open(out / "summary.json", encoding="utf-8") as f:
        return json.load(f)


def test_levels_say_whether_and_why_they_stopped(tmp_path):
    """Capped levels are 'not converged (DIVERGED_MAXITS)' in summary.json and in a final
    warning; a loose gradient tolerance is met and reported as converged."""
    capped = run_cli([*SMALL, "-max_it", "3", "-outdir", str(tmp_path / "capped")], timeout=300)
    assert capped.returncode == 0, capped.stderr
    s = _summary(tmp_path / "capped")
    assert s["converged"] is False
    for lv in s["levels"]:
        assert lv["converged"] is False and lv["reason"] == "DIVERGED_MAXITS"
        assert len(lv["gradient_norms"]) == lv["alternations"] == 3
        assert all(g > 0 for g in lv["gradient_norms"])
    assert "not converged on level 4 (DIVERGED_MAXITS), 5 (DIVERGED_MAXITS)" in capped.stdout

    loose = run_cli([*SMALL, "-max_it", "40", "-gtol", "0.9", "-ftol", "1",
                     "-outdir", str(tmp_path / "loose")], timeout=300)
    assert loose.returncode == 0, loose.stderr
    s = _summary(tmp_path / "loose")
    assert s["converged"] is True and "not converged" not in loose.stdout
    for lv in s["levels"]:
        norms = lv["gradient_norms"]
        assert lv["reason"] == "CONVERGED_GRADIENT" and lv["alternations"] < 40
        assert norms[-1] <= 0.9 * max(norms)


def test_same_average_on_one_and_two_ranks(tmp_path):
    """The default example at level 7 with the default solver, every level converged: the
    averages on 1 and 2 ranks agree to 1e-6 in V and the final energies to 1e-8 (measured:
    9e-14 and 2e-14; the solves and smoothers are partition independent, only roundoff
    differs, and no line search of this run is decided by it)."""
    runs = {}
    for ranks in (1, 2):
        out = tmp_path / f"ranks{ranks}"
        result = run_cli(["-level", "7", "-figures", "0", "-outdir", str(out)],
                         ranks=ranks, timeout=600)
        assert result.returncode == 0, result.stderr
        s = _summary(out)
        assert all(lv["converged"] for lv in s["levels"]), s["levels"]
        with h5py.File(out / "average.h5", "r") as f:
            fields = {k: f[k][()] for k in ("V", "displacement_0", "displacement_1")}
        runs[ranks] = fields, s["levels"][-1]["final_energy"]
    (f1, e1), (f2, e2) = runs[1], runs[2]
    assert np.max(np.abs(f1["V"] - f2["V"])) < 1e-6
    for key in ("displacement_0", "displacement_1"):
        assert np.max(np.abs(f1[key] - f2[key])) < 1e-6, key
    assert abs(e1 - e2) / abs(e1) < 1e-8


@pytest.mark.parametrize("p, expected", [(4.0, 8.0 + 8.0), (2.0, 2.0 + 8.0)])
def test_stretch_modulus_of_the_density(p, expected):
    """d^2/dt^2 W(I + t e1 e1^T) at 0 is 8 a1 + 8 a3 for p = 4, 2 a1 + 8 a3 for p = 2
    (r = s = 2: Gamma''(1) = s (s + 1) + r (r - 1) = 8), in 2D as in 3D."""
    for dim in (2, 3):
        problem, lev, _ = small_problem(dim=dim, level=4, a1=1.0, a2=0.0, a3=1.0, p=p)
        assert problem.stretch_modulus() == pytest.approx(expected, rel=1e-5)
        problem.destroy()
        lev.destroy()


@pytest.mark.mpi
def test_remembered_evaluation_is_the_evaluation():
    """The energy remembered for (u, V) is returned only for that same (u, V): a change of u
    in place, or of V, is evaluated again and equals a fresh evaluation."""
    from problems import smooth_displacement, smooth_scalar

    problem, lev, _ = small_problem(dim=2, level=4)
    fresh, _, _ = small_problem(dim=2, level=4)
    V = smooth_scalar(lev)
    u = smooth_displacement(lev, 0.2 * lev.h)
    g, g_fresh = lev.dav.createGlobalVec(), lev.dav.createGlobalVec()
    first = problem.shape_energy(1, u, V, grad=g)
    again = problem.shape_energy(1, u, V)
    assert again == first and problem.evaluations == 1
    previous = first
    for change in (lambda: u.scale(1.5), lambda: V.scale(0.9)):  # in place: same Vec objects
        change()
        terms = problem.shape_energy(1, u, V, grad=g)
        assert terms == fresh.shape_energy(1, u, V, grad=g_fresh) and terms != previous
        g.axpy(-1.0, g_fresh)
        assert g.norm() == 0.0
        previous = terms
    assert problem.evaluations == 3
    for obj in (V, u, g, g_fresh):
        obj.destroy()
    problem.destroy()
    fresh.destroy()
    lev.destroy()


def _final(out):
    s = _summary(out)
    return s["levels"][-1]


def test_elastic_initial_hessian_converges_where_the_metric_stalls(tmp_path):
    """One level of the bars (33^2) from the identity, the same budget of alternations: the
    LMVM descent whose initial Hessian models the elastic stiffness and the mismatch reaches
    the stopping test; the metric alone (the paper's H1 Riesz map) does not, and ends at a
    higher energy."""
    one = ["-level", "5", "-coarse_level", "5", "-figures", "0", "-max_it", "150"]
    lv = {}
    for h0 in ("elastic", "metric"):
        result = run_cli([*one, "-h0", h0, "-outdir", str(tmp_path / h0)], timeout=300)
        assert result.returncode == 0, result.stderr
        lv[h0] = _final(tmp_path / h0)
    assert lv["elastic"]["reason"] == "CONVERGED_GRADIENT", lv["elastic"]
    assert lv["metric"]["reason"] == "DIVERGED_MAXITS", lv["metric"]
    assert lv["elastic"]["final_energy"] < lv["metric"]["final_energy"]
    norms = {k: v["gradient_norms"] for k, v in lv.items()}
    assert norms["elastic"][-1] / max(norms["elastic"]) < 0.1 * norms["metric"][-1] / max(
        norms["metric"])


def test_default_example_converges_on_every_level(tmp_path):
    """The default bars at 65^2 with the default solver: every level meets the stopping
    test, and the deformations stay fold-free."""
    result = run_cli(["-level", "6", "-figures", "0", "-outdir", str(tmp_path)], timeout=600)
    assert result.returncode == 0, result.stderr
    s = _summary(tmp_path)
    assert s["converged"] is True, [(lv["level"], lv["reason"]) for lv in s["levels"]]
    for lv in s["levels"]:
        assert lv["reason"] == "CONVERGED_GRADIENT"
        assert min(lv["min_det"]) > 0.5
    assert "not converged" not in result.stdout


def test_time_left_from_the_gradient_decay():
    """|g| halving every alternation at 2 s each, 1/64 of its largest value, gtol 1/256: two
    more halvings, about 4 s; a flat |g| gives no estimate."""
    from petscavg.solvers.progress import time_left as _time_left

    norms = [2.0**-k for k in range(7)]
    assert _time_left(norms, 2.0**-8, [2.0] * 7, 100) == "  ~4 s left"
    assert _time_left(norms, 2.0**-8, [2.0] * 7, 1) == "  ~2 s left"  # capped by max_it
    assert _time_left([1.0] * 7, 1e-2, [2.0] * 7, 100) == "  (|g| not falling)"
    assert _time_left(norms, 0.1, [2.0] * 7, 100) == "  (gtol met)"


def test_gradient_shares_name_the_inputs_that_hold_it():
    """Largest first, as a share of the sum of squares, at most 3 and at least 5 % each."""
    from petscavg.solvers.progress import gradient_shares

    assert gradient_shares([3.0, 4.0, 0.0], ["a", "b", "c"]) == \
        "64 % input 1 (b), 36 % input 0 (a)"
    assert gradient_shares([1.0, 10.0, 2.0, 3.0], list("abcd")) == \
        "88 % input 1 (b), 8 % input 3 (d)"  # c holds 3.5 %
    assert gradient_shares([0.0, 0.0], ["a", "b"]) == ""


def test_a_capped_level_says_which_inputs_hold_the_gradient(tmp_path):
    """Two copies of one bar and another: the copies hold equal parts of |g|^2, the parts add
    up to the stopping test's |g|, and the capped level's log names the inputs."""
    out = tmp_path / "out"
    result = run_cli(["-shapes", "bar:180,bar:180,bar:118", "-level", "4", "-coarse_level",
                      "4", "-max_it", "3", "-figures", "0", "-outdir", str(out)], timeout=120)
    assert result.returncode == 0, result.stderr
    lv = _summary(out)["levels"][-1]
    parts = lv["gradient_norm_by_shape"]
    assert len(parts) == 3 and all(x > 0 for x in parts)
    assert parts[0] == pytest.approx(parts[1], rel=1e-12)
    assert parts[2] != pytest.approx(parts[0], rel=1e-3)
    assert np.sqrt(sum(x * x for x in parts)) == pytest.approx(lv["gradient_norms"][-1],
                                                              rel=1e-12)
    line = next(ln for ln in result.stdout.splitlines() if "|g|^2 by input" in ln)
    assert "input 0 (bar:180)" in line and "input 1 (bar:180)" in line
    assert "input 2 (bar:118)" in line
