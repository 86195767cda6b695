"""Prints the tangent model's product and inverse applied to a fixed displacement (for
test_tangent, run on 1 and 2 ranks)."""

import json

import conftest  # noqa: F401  (PETSc initialised as in the tests)
from problems import small_problem, smooth_displacement, smooth_scalar
from petscavg.solvers.riesz import TangentModel

problem, lev, _ = small_problem(dim=2, level=5)
V, u = smooth_scalar(lev), smooth_displacement(lev, 0.3 * lev.h)
model = TangentModel(lev, 0.05, problem.hessian_model(0)[1])
model.update(problem.tangent_stencil(0, u, V))
x = smooth_displacement(lev, 1.0, seed=3)
y, z = x.duplicate(), x.duplicate()
model.mult(x, y)
model.apply(x, z)
values = {"mult": y.norm(), "apply": z.norm(), "dot": y.dot(z)}  # collective
if lev.comm.rank == 0:
    print(json.dumps(values))
for obj in (model, problem):
    obj.destroy()
for vec in (V, u, x, y, z):
    vec.destroy()
lev.destroy()
