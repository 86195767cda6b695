"""The joint segmentation and averaging of grey images: the model (4.3).

    E_joint = 1/n sum_i ( E_AT[u_i, v_i, u_i^0] + W_i[Phi_i] + gamma F[v_i, Phi_i, V] )
              + mu L[V]

The grey inputs' smoothed images u_i and edge phase fields v_i are unknowns beside V and the
Phi_i.  On every level they start from the separate segmentation (4.1) of each image
(:func:`~petscavg.solvers.segmentation.segmented_fields`); each alternation then adds, after
the deformation step, the two exact block minimisations of section 5's conditions
<delta_u_i E_joint, zeta> = 0 and <delta_v_i E_joint, theta> = 0, both SPD:

    (alpha M + beta L[v_i^2 + k]) u_i = alpha M u_i^0,
    (beta M[|grad u_i|^2] + nu (eps L + M / (4 eps)) + gamma / eps M[c^2 + (1 - c)^2]) v_i
        = nu / (4 eps) M 1 + gamma / eps M[c^2] 1,

with c = V o Phi_i at the Gauss points (the mismatch's own quadrature, V = 1 outside Omega):
the second is the segmentation's v-system plus the mismatch with the average, so an edge
that is blurred or missing in one image is drawn where V o Phi_i has it.  Each step lowers
E_joint, so the alternation's energy still never increases.  chi_i follows u_i (the smooth
threshold of the separate segmentation); (4.3) weighs W over all of Omega, so ``-joint 1``
makes the elastic domain homogeneous unless ``-elastic_domain`` is given.  The checkpoints
within a level hold u_i, v_i and chi_i (:meth:`JointSegmentation.fields`), so a restart is
exact as without the joint model.

Collective on the level's communicator.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ..inputs.grey import GreyShape
from ..model.energy import LevelProblem
from .segmentation import CHI_WIDTH, Segmentation


class JointSegmentation:
    """The u_i- and v_i-steps of (4.3) for the grey inputs of one level.  Collective.

    ``inputs`` and ``masks`` are the level's input fields (v_i, chi_i), updated in place, so
    that what is written at the end of the level is the jointly segmented v_i.
    """

    def __init__(self, problem: LevelProblem, shapes: list, inputs: list, masks: list,
                 params, eps: float):
        self.problem = problem
        self.level = lev = problem.level
        self.inputs, self.masks = inputs, masks
        self.gamma = params.gamma
        self.eps = float(eps)
        self.seg = Segmentation(lev, eps, params.segmentation())
        self.grey = [i for i, s in enumerate(shapes) if isinstance(s, GreyShape)]
        self.thresholds = {i: shapes[i].threshold for i in self.grey}
        self.u0, self.u = {}, {}
        for i in self.grey:
            u0 = lev.da.createGlobalVec()
            u0.setArray(shapes[i].grey_values(lev.node_coordinates(), lev.h))
            self.u0[i] = u0
            self.u[i] = u0.copy()
        self.energies: dict = {}

    def start(self) -> None:
        """The u_i-step for the level's starting v_i (the energy then includes E_AT from
        the first alternation on).  Collective."""
        for i in self.grey:
            self.seg.solve_u(self.u0[i], self.inputs[i], self.u[i])
            self.energies[i] = self.seg.energy(self.u[i], self.inputs[i], self.u0[i])
        self._publish()

    def fields(self) -> dict:
        """The state a checkpoint must hold (name: vector): u_i, v_i and chi_i of every grey
        input."""
        out = {}
        for i in self.grey:
            out.update({f"joint_u_{i}": self.u[i], f"joint_v_{i}": self.inputs[i],
                        f"joint_chi_{i}": self.masks[i]})
        return out

    def resume(self, load) -> None:
        """The state of a checkpoint (``load(fields())`` fills the vectors) instead of
        :meth:`start`: the restarted level goes on from exactly the u_i, v_i, chi_i it
        had.  Collective."""
        load(self.fields())
        for i in self.grey:
            self.problem.set_input(i, self.inputs[i], self.masks[i])
            self.energies[i] = self.seg.energy(self.u[i], self.inputs[i], self.u0[i])
        self._publish()

    def step(self, displacements: list, V: PETSc.Vec) -> list:
        """One u_i-step and one v_i-step for every grey input, at the current V and Phi_i;
        the level problem sees the new v_i (and chi_i).  Returns the KSP iterations of each
        (u, v) pair.  Collective."""
        its = []
        for i in self.grey:
            v = self.inputs[i]
            its_u = self.seg.solve_u(self.u0[i], v, self.u[i])
            its_v = self._solve_v(i, displacements[i], V)
            self._threshold(i)
            self.problem.set_input(i, v, self.masks[i])
            self.energies[i] = self.seg.energy(self.u[i], v, self.u0[i])
            its.append((its_u, its_v))
        self._publish()
        return its

    def _solve_v(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> int:
        """The v_i-system: (4.1)'s with gamma F_i's terms, c = V o Phi_i."""
        c = self.problem.composed_values(i, u, V)
        couple = self.gamma / self.eps
        return self.seg.solve_v(self.u[i], self.inputs[i],
                                coupling=(couple * (c * c + (1.0 - c) ** 2), couple * c * c))

    def _threshold(self, i: int) -> None:
        """chi_i: the smooth threshold of u_i, as the separate segmentation makes it."""
        u = self.u[i].getArray(readonly=True)
        self.masks[i].setArray(0.5 * (1.0 + np.tanh((u - self.thresholds[i]) / CHI_WIDTH)))

    def _publish(self) -> None:
        self.problem.segmentation_energy = (sum(self.energies.values())
                                            / self.problem.n_shapes)

    def destroy(self) -> None:
        for vec in list(self.u0.values()) + list(self.u.values()):
            vec.destroy()
        self.seg.destroy()
