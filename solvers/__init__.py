"""Numerics and physics of micropump-env: spectral elements (PN-PN-2) for the incompressible
Navier-Stokes equations on extruded meshes, and (later modules) Force-Coupling Method particles.
Knows nothing of Gymnasium."""

from .geometry import lobed_mesh
from .mesh import ExtrudedMesh, Mesh1D, Mesh2D, box_mesh, graded_breakpoints

__all__ = ["ExtrudedMesh", "Mesh1D", "Mesh2D", "box_mesh", "graded_breakpoints", "lobed_mesh"]
