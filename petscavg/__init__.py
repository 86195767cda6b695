"""petscavg: nonlinear elastic shape averaging (Rumpf & Wirth 2009) on PETSc DMDA grids.

The package follows the data flow of a run:

    options -> shapes -> grid (DMDA levels) -> phasefield (chi_i, v_i)
            -> energy (W, F, L on quadrature points) -> vstep (KSP) / deformation (TAO + riesz)
            -> multilevel (driver) -> output (HDF5 + XDMF, summary.json)

``kernels`` holds the numerical kernels on local arrays (no PETSc).
"""

__version__ = "0.1.0"
