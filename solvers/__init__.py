"""Generic numerics of micropump-env; knows nothing of pumps, Gymnasium or agents.

- ``solvers.sem``: spectral elements (PN-PN-2) for the incompressible Navier-Stokes equations on
  extruded meshes: quadrature, meshes, the lobed geometry, operators, fast diagonalisation,
  Stokes, the time stepper and its numba kernels.
- ``solvers.fcm``: Force-Coupling Method particles on those meshes: envelopes (spreading and
  averaging), particle forces, the two-way coupling and its numba kernels.
- ``solvers.exact``, ``solvers.validation``: exact solutions and verification runs.
- ``solvers.io`` (atomic writes of files and figures), ``solvers.vtk`` (flow fields for
  ParaView), ``solvers.plot`` (mesh pictures).
"""

__all__ = ["exact", "fcm", "io", "plot", "sem", "validation", "vtk"]
