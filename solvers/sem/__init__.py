"""Spectral-element numerics: PN-PN-2 elements on extruded meshes (x1-x2 mesh x x3 line).

``quadrature`` (GLL and Gauss rules, Lagrange matrices), ``mesh`` (1D, 2D and extruded meshes,
boxes), ``geometry`` (the lobed channel, wall distances), ``operators`` (mass, stiffness,
divergence, gradients, fluxes), ``fast_diag`` (factorized Helmholtz and pressure solves),
``stokes`` (coupled Uzawa-PCG), ``navier_stokes`` (the BDF2/EXT2 time stepper of B flows in
lockstep, with sub-steps where the CFL limit asks, and its B = 1 case), ``kernels`` (numba),
``memory`` (the memory estimate every mesh is checked against). Units: um, s, rho = 1.
"""

from .fast_diag import IMPLEMENTATIONS, clear_cache, helmholtz_solver, pressure_solver
from .geometry import Cavity, is_lobed, lobed_area, lobed_mesh, plane_walls, wall_distance
from .memory import MeshTooLargeError, available_bytes, check_memory, estimate_bytes, memory_terms
from .mesh import ExtrudedMesh, Mesh1D, Mesh2D, box_mesh, graded_breakpoints, structured_mesh2d
from .navier_stokes import (
    DEFAULT_THREADS,
    MAX_SUBSTEP_LEVEL,
    SCHEMES,
    BatchNavierStokes,
    CFLError,
    FlowBatch,
    FlowState,
    FlowView,
    Holder,
    NavierStokes,
    PendingStep,
    SimulationBlowUpError,
    bdf_ext,
    solve_stokes,
)
from .operators import Operators
from .quadrature import check_order, element_basis, gauss, gll
from .stokes import StokesConvergenceError, StokesSolver

__all__ = ["BatchNavierStokes", "CFLError", "Cavity", "DEFAULT_THREADS", "ExtrudedMesh",
           "FlowBatch", "FlowState", "FlowView", "Holder", "IMPLEMENTATIONS", "MAX_SUBSTEP_LEVEL",
           "Mesh1D", "Mesh2D", "MeshTooLargeError", "NavierStokes", "Operators", "PendingStep",
           "SCHEMES", "SimulationBlowUpError", "StokesConvergenceError", "StokesSolver",
           "available_bytes", "bdf_ext", "box_mesh", "check_memory", "check_order", "clear_cache",
           "element_basis", "estimate_bytes", "gauss", "gll", "graded_breakpoints",
           "helmholtz_solver", "is_lobed", "lobed_area", "lobed_mesh", "memory_terms",
           "plane_walls", "pressure_solver", "solve_stokes", "structured_mesh2d", "wall_distance"]
