"""The L-BFGS descent of ``-descent lbfgs`` (solvers/lbfgs.py): one TAO of the python type
for all shapes, a quasi-Newton history per shape.

Its direction is checked against the BFGS inverse Hessian written out as a dense matrix, its
steps against TAO LMVM's (bit for bit without a history, to roundoff within one solve with
one), and its recovery from a failed line search on an objective made to fail.
"""

from __future__ import annotations

import numpy as np
import pytest
from petsc4py import PETSc

from problems import identity_start, small_problem

from petscavg import compat
from petscavg.solvers.deformation import DeformationSolver
from petscavg.solvers import lbfgs
from petscavg.solvers.lbfgs import History, QuasiNewton
from petscavg.solvers.riesz import RieszMap


def _vec(values) -> PETSc.Vec:
    vec = PETSc.Vec().createSeq(len(values), comm=PETSc.COMM_SELF)
    vec.setArray(np.asarray(values, dtype=float))
    return vec


@pytest.mark.parametrize("single", [False, True])
def test_two_loop_is_the_bfgs_inverse_hessian(single):
    """d = H g by the two-loop recursion equals the dense BFGS update H_{k+1} = (I - rho s
    y^T) H_k (I - rho y s^T) + rho s s^T from H_0 = the initial Hessian's inverse (a
    diagonal here), pair after pair, oldest first; with a full history only the newest pairs
    count.  In single precision the pairs are the rounded ones and H is exactly theirs."""
    rng = np.random.default_rng(3)
    n, size = 7, 3
    scale = rng.uniform(0.5, 2.0, n)  # H0^-1 = diag(1/scale)

    def h0(dual, primal):
        primal.setArray(dual.getArray() / scale)

    history = History(size, single=single)
    pairs = []
    for _ in range(size + 2):
        s = rng.standard_normal(n)
        y = scale * s + 0.3 * rng.standard_normal(n)  # curvature s^T y > 0
        assert s @ y > 0
        history.push(_vec(s), _vec(y))
        if single:
            s, y = s.astype(np.float32).astype(float), y.astype(np.float32).astype(float)
        pairs.append((s, y))
    assert len(history) == size
    kept = pairs[-size:]
    for (s, y), (vs, vy, sy) in zip(kept, history.pairs):
        if single:
            vs, vy = vs.astype(float), vy.astype(float)
        else:
            vs, vy = vs.getArray(), vy.getArray()
        assert np.array_equal(vs, s) and np.array_equal(vy, y)
        assert sy == pytest.approx(s @ y, rel=1e-14)
    # a pair of negative curvature is not kept
    history.push(_vec(np.ones(n)), _vec(-np.ones(n)))
    assert len(history) == size and np.array_equal(np.asarray(history.pairs[-1][0], float)
                                                   if single else history.pairs[-1][0].getArray(),
                                                   kept[-1][0])
    H = np.diag(1.0 / scale)
    for s, y in kept:
        rho = 1.0 / (s @ y)
        left = np.eye(n) - rho * np.outer(s, y)
        H = left @ H @ left.T + rho * np.outer(s, s)
    g = rng.standard_normal(n)
    quasi = QuasiNewton(_vec(np.zeros(n)), None)
    quasi.history, quasi.h0 = history, h0
    d = _vec(np.zeros(n))
    quasi._direction(_vec(g), d)
    assert np.allclose(d.getArray(), H @ g, rtol=1e-12, atol=1e-12 * np.abs(H @ g).max())
    if not single:  # a history cleared keeps its vectors for the next pairs: no new ones
        handles = {v.handle for pair in history.pairs for v in pair[:2]}
        history.clear()
        assert len(history) == 0
        history.push(_vec(pairs[0][0]), _vec(pairs[0][1]))
        assert {v.handle for v in history.pairs[0][:2]} <= handles
    history.destroy()
    quasi.destroy()


@pytest.fixture
def double_histories(monkeypatch):
    """The histories in double precision in 3D too: LMVM's arithmetic, for the bitwise
    comparisons."""
    monkeypatch.setattr(lbfgs, "SINGLE_PRECISION", {2: False, 3: False})


def _descents(dim: int, method: str, count: int, steps: int, options: dict) -> np.ndarray:
    problem, lev, params = small_problem(dim, 4)
    riesz = RieszMap(lev, params.sigma)
    zeros, V, vsolver = identity_start(problem, lev, params)
    opts = PETSc.Options()
    for name, value in options.items():
        opts[name] = value
    try:
        solver = DeformationSolver(problem, riesz, steps, method, "elastic")
        u = lev.dav.createGlobalVec()
        u.set(0.0)
        for _ in range(count):
            solver.descend(0, u, V)
        result = u.getArray().copy()
        assert np.abs(result).max() > 0.0
        if method == "lbfgs":
            assert len(solver.taos) == 1 and solver.taos[0].getType() == "python"
            assert len(solver.histories[0]) <= int(options.get("phi_tao_lmvm_mat_lmvm_hist_size", 3 if dim == 3 else 5))
    finally:
        for name in options:
            del opts[name]
    for obj in (u, solver, *zeros, V, vsolver, riesz, problem):
        obj.destroy()
    lev.destroy()
    return result


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_without_a_history_the_steps_are_lmvms(dim, double_histories):
    """With no history (-phi_tao_lmvm_mat_lmvm_hist_size 0) both descents are H^-1-
    preconditioned steepest descent with the same Armijo line search: three descents of
    three steps give the same deformation bit for bit."""
    options = {"phi_tao_lmvm_mat_lmvm_hist_size": "0"}
    ours = _descents(dim, "lbfgs", 3, 3, options)
    lmvm = _descents(dim, "lmvm", 3, 3, options)
    assert np.array_equal(ours, lmvm)


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_within_one_solve_the_steps_are_lmvms(dim, double_histories):
    """With a history, one descent of 8 steps from the identity (pairs made and used within
    the solve, one of them rejected by the curvature test in 2D) gives LMVM's deformation
    bit for bit."""
    ours = _descents(dim, "lbfgs", 1, 8, {})
    lmvm = _descents(dim, "lmvm", 1, 8, {})
    assert np.array_equal(ours, lmvm)


@pytest.mark.mpi
def test_single_precision_histories_take_nearly_the_same_steps():
    """3D's default histories in single precision: the same 8-step descent as in double
    precision to a millionth of the displacement (the pairs rounded, H exactly theirs)."""
    single = _descents(3, "lbfgs", 1, 8, {})
    lbfgs.SINGLE_PRECISION, saved = {2: False, 3: False}, lbfgs.SINGLE_PRECISION
    try:
        double = _descents(3, "lbfgs", 1, 8, {})
    finally:
        lbfgs.SINGLE_PRECISION = saved
    assert not np.array_equal(single, double)
    assert np.abs(single - double).max() <= 1e-6 * np.abs(double).max()


def test_a_failed_line_search_restores_the_iterate_and_clears_the_history():
    """An objective that turns every point but the last iterate into a fold once the
    history holds a pair: the line search of the quasi-Newton step fails, the solve goes
    back to the iterate where it started, clears the history and tries the gradient step,
    whose line search fails too; u is left at that iterate, the reason is TAO's."""
    n = 5
    centre = np.linspace(1.0, 2.0, n)
    weights = np.linspace(1.0, 4.0, n)
    state = {"poisoned": False, "calls": 0}

    def objective(tao, x, grad):
        state["calls"] += 1
        a = x.getArray(readonly=True)
        if state["poisoned"] and not np.array_equal(a, quasi.x_old.getArray(readonly=True)):
            return compat.FOLD_VALUE
        grad.setArray(weights * (a - centre))
        return float(0.5 * np.sum(weights * (a - centre) ** 2))

    def h0(dual, primal):
        dual.copy(primal)

    g = _vec(np.zeros(n))
    quasi = QuasiNewton(g, objective)
    tao = PETSc.TAO().create(comm=PETSc.COMM_SELF)
    tao.setType("python")
    tao.setPythonContext(quasi)
    tao.setObjectiveGradient(quasi.objective_gradient, g)
    tao.setTolerances(gatol=0.0, grtol=0.0, gttol=0.0)
    u = _vec(np.zeros(n))
    tao.setSolution(u)
    opts = PETSc.Options()
    opts["tao_ls_type"] = "armijo"
    try:
        tao.setFromOptions()
    finally:
        del opts["tao_ls_type"]
    tao.setUp()
    history = History(3)
    taken, reason, _ = quasi.descend(tao, u, history, h0, 2)  # two steps: one pair
    assert taken == 2 and len(history) >= 1
    start = u.getArray().copy()
    state["poisoned"] = True
    quasi.x_old.setArray(start)  # the start of the next solve counts as the last iterate
    calls = state["calls"]
    taken, reason, _ = quasi.descend(tao, u, history, h0, 5)
    assert reason == compat.TAO_REASON.DIVERGED_LS_FAILURE
    assert taken == 0
    assert np.array_equal(u.getArray(), start)
    assert len(history) == 0
    # two solves (the quasi-Newton one, then the gradient step's), each a line search's
    # worth of folded trials after its evaluation at the start
    assert state["calls"] - calls > 2 * 2
    # a failure on the last step allowed (which PETSc 3.18 reports as DIVERGED_MAXITS)
    state["poisoned"] = False
    taken, reason, _ = quasi.descend(tao, u, history, h0, 2)
    assert taken == 2 and len(history) >= 1
    start = u.getArray().copy()
    state["poisoned"] = True
    quasi.x_old.setArray(start)
    taken, reason, _ = quasi.descend(tao, u, history, h0, 1)
    assert reason == compat.TAO_REASON.DIVERGED_LS_FAILURE and taken == 0
    assert np.array_equal(u.getArray(), start)
    tao.destroy()
    history.destroy()
    for vec in (g, u):
        vec.destroy()
