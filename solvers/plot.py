"""Pictures of meshes (matplotlib, Agg backend; files written atomically)."""

from __future__ import annotations

import numpy as np

from .io import save_figure_atomic
from .sem.mesh import Mesh2D
from .sem.quadrature import element_basis, interpolation_matrix

__all__ = ["plot_mesh2d"]


def plot_mesh2d(m2: Mesh2D, path: str, title: str = "", points: bool = True) -> None:
    """Draw the x1-x2 elements (curved edges through the isoparametric map) and GLL points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    z = element_basis(m2.N)["z"]
    t = np.linspace(-1, 1, 33)
    Il = interpolation_matrix(z, t)
    fig, ax = plt.subplots(figsize=(10, 10 * np.ptp(m2.Y) / max(np.ptp(m2.X), 1e-12) + 1))
    for e in range(m2.E):
        x, y = m2.x[e], m2.y[e]
        for edge in (0, -1):
            ax.plot(Il @ x[edge, :], Il @ y[edge, :], "k-", lw=0.8)
            ax.plot(Il @ x[:, edge], Il @ y[:, edge], "k-", lw=0.8)
        if points:
            ax.plot(x.ravel(), y.ravel(), ".", color="tab:blue", ms=2)
    ax.set_aspect("equal")
    ax.set_xlabel("x1 (um)")
    ax.set_ylabel("x2 (um)")
    ax.set_title(title or f"{m2.E} elements, N = {m2.N}")
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=130)
    plt.close(fig)
