"""Numerical kernels on local arrays: no PETSc, no MPI.

``quadrature``  Q1 basis functions and the 2-point Gauss rule on the unit cell.
``elasticity``  the polyconvex energy density (2.1) and its first Piola-Kirchhoff stress.
``phasefield``  the edge phase field and smoothed mask from a signed distance (section 4).
``assembly``    the per-cell loops (numba) of the discrete energy, its gradient and the v-system.
"""
