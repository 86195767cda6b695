"""petscavg: nonlinear elastic shape averaging (Rumpf & Wirth 2009) on PETSc DMDA grids.

The subpackages follow the data flow of a run:

    options -> inputs (files -> masks in one frame) -> grid (DMDA levels)
            -> model (chi_i, v_i; the energy (4.2); V o Phi_i across ranks)
            -> solvers (v-step KSP, H1 Riesz map, TAO descent, multilevel driver)
            -> output (HDF5 + XDMF, summary.json) -> post (figures, surfaces, NIfTI)

``kernels`` holds the numerical kernels on local arrays (no PETSc).  A lower layer never
imports a higher one.
"""

__version__ = "0.1.0"
