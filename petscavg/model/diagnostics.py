"""What a level's result is made of, beyond the unknowns: the derived fields that are written.

Per shape i: the deformed mask chi_i o Phi_i^-1 (:mod:`petscavg.model.pushforward`), and at the
centre of each cell det D Phi_i, |D Phi_i|_2, |cof D Phi_i|_2 (3D) and the weighted energy
density ((1 - delta) chi_i + delta) W(D Phi_i); the average object is the mean of the deformed
masks.  :class:`LevelFields` holds them with the level's unknowns for the writers of
:mod:`petscavg.output.fields`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from ..grid.level import Level
from ..kernels import elasticity
from ..kernels.quadrature import q1_basis
from .pushforward import deformed_mask


def cell_diagnostics(level: Level, u: PETSc.Vec, omega_nodes: PETSc.Vec | None,
                     material) -> dict:
    """det, |D Phi|, |cof D Phi| (3D) and weighted W at the centre of each owned cell."""
    d = level.dim
    ug = level.ghosted(u, dof=d)
    _, dn = q1_basis(np.full((1, d), 0.5))
    dn = dn[0] / level.h  # (nc, d)
    F = np.einsum("eci,cj->eij", ug[level.corner], dn) + np.eye(d)
    det = np.linalg.det(F)
    out = {"det": det, "length": np.linalg.norm(F, axis=(1, 2))}
    if d == 3:
        safe = np.where(np.abs(det) > 1e-300, det, 1e-300)
        cof = safe[:, None, None] * np.linalg.inv(np.where(np.abs(det[:, None, None]) > 1e-300,
                                                           F, np.eye(d))).swapaxes(1, 2)
        out["area"] = np.linalg.norm(cof, axis=(1, 2))
    W = elasticity.density(F, material)
    if omega_nodes is not None:
        og = level.ghosted(omega_nodes)
        W = W * og[level.corner].mean(axis=1)
    out["energy_density"] = np.where(np.isfinite(W), W, np.nan)
    return out


@dataclass
class LevelFields:
    """The unknowns of a level (borrowed) and its derived fields (owned: ``destroy()``)."""

    level: Level
    V: PETSc.Vec
    inputs: list
    masks: list
    displacements: list
    deformed: list
    average: PETSc.Vec
    cells: list

    def destroy(self) -> None:
        for vec in self.deformed + [self.average]:
            vec.destroy()
        self.deformed, self.cells = [], []


def level_fields(level: Level, V: PETSc.Vec, inputs: list, masks: list, displacements: list,
                 params) -> LevelFields:
    """The derived fields of a level for the parameters' material.  Collective."""
    material = (params.a1, params.a2, params.a3, params.p, params.q, params.r, params.s)
    deformed = [deformed_mask(level, u, chi) for chi, u in zip(masks, displacements)]
    average = deformed[0].duplicate()
    average.set(0.0)
    for p in deformed:
        average.axpy(1.0 / len(deformed), p)
    cells = []
    for chi, u in zip(masks, displacements):
        omega = None
        if not params.homogeneous:
            omega = chi.copy()
            omega.scale(1.0 - params.delta)
            omega.shift(params.delta)
        cells.append(cell_diagnostics(level, u, omega, material))
        if omega is not None:
            omega.destroy()
    return LevelFields(level, V, inputs, masks, displacements, deformed, average, cells)
