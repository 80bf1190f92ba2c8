"""Flow fields as VTK files that ParaView opens: legacy-format unstructured grids in which
every spectral element is split into N^3 linear hexahedra through its GLL points, with the
velocity (and optional scalars) as point data. Written atomically."""

from __future__ import annotations

import numpy as np

from .io import write_atomic
from .sem.operators import Operators

__all__ = ["write_vtk"]


def write_vtk(path: str, ops: Operators, u: np.ndarray, scalars: dict | None = None,
              title: str = "micropump flow field") -> None:
    """Write velocity u (3, n2, nz) on the mesh of ``ops`` to ``path`` (.vtk)."""
    X = ops.coordinates_local()  # (3, E2, a, b, K, c)
    ul = ops.to_local(u)
    m2, mz, n1 = ops.mesh.mesh2d, ops.mesh.meshz, ops.N + 1
    E2, K = m2.E, mz.K
    pts = X.reshape(3, -1).T
    vel = ul.reshape(3, -1).T
    idx = np.arange(pts.shape[0]).reshape(E2, n1, n1, K, n1)
    a, b, c = np.meshgrid(np.arange(ops.N), np.arange(ops.N), np.arange(ops.N), indexing="ij")
    a, b, c = a.ravel(), b.ravel(), c.ravel()
    cells = []
    for e in range(E2):
        for k in range(K):
            I = idx[e, :, :, k, :]
            # VTK_HEXAHEDRON order: bottom face (c) counter-clockwise, then top face (c + 1)
            cells.append(np.stack([I[a, b, c], I[a + 1, b, c], I[a + 1, b + 1, c],
                                   I[a, b + 1, c], I[a, b, c + 1], I[a + 1, b, c + 1],
                                   I[a + 1, b + 1, c + 1], I[a, b + 1, c + 1]], axis=1))
    cells = np.concatenate(cells)
    lines = ["# vtk DataFile Version 3.0", title[:250], "ASCII", "DATASET UNSTRUCTURED_GRID",
             f"POINTS {pts.shape[0]} double"]
    lines += [" ".join(f"{v:.9g}" for v in p) for p in pts]
    lines.append(f"CELLS {cells.shape[0]} {cells.shape[0] * 9}")
    lines += ["8 " + " ".join(map(str, cl)) for cl in cells]
    lines.append(f"CELL_TYPES {cells.shape[0]}")
    lines += ["12"] * cells.shape[0]
    lines.append(f"POINT_DATA {pts.shape[0]}")
    lines.append("VECTORS velocity double")
    lines += [" ".join(f"{v:.9g}" for v in w) for w in vel]
    for name, val in (scalars or {}).items():
        vl = ops.to_local(val).ravel()
        lines += [f"SCALARS {name} double 1", "LOOKUP_TABLE default"]
        lines += [f"{v:.9g}" for v in vl]
    write_atomic(path, "\n".join(lines) + "\n")
