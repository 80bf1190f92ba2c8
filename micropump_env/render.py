"""rgb_array frames: walls, particles and the velocity field in the plane x3 = 0."""

from __future__ import annotations

import numpy as np


def render_pump(pump, nx: int = 25, ny: int = 9) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    ops = pump.ops
    m2 = ops.mesh.mesh2d
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=80)
    FigureCanvasAgg(fig)
    # walls: the bottom and top edges of the mesh
    ax.plot(m2.X[:, 0], m2.Y[:, 0], "k-", lw=2)
    ax.plot(m2.X[:, -1], m2.Y[:, -1], "k-", lw=2)
    xs = np.linspace(m2.X.min() + 0.3, m2.X.max() - 0.3, nx)
    pts = []
    for x in xs:
        col = int(np.clip(np.searchsorted(m2.X[:, 0], x) - 1, 0, m2.X.shape[0] - 2))
        lo, hi = m2.Y[col, 0], m2.Y[col, -1]
        for y in np.linspace(lo + 0.2, hi - 0.2, ny):
            pts.append((x, y, 0.0))
    pts = np.array(pts)
    u = ops.evaluate(pump.sim.ns.u[:2], pts)
    ax.quiver(pts[:, 0], pts[:, 1], u[0], u[1], color="tab:blue", scale_units="xy",
              angles="xy", width=0.003)
    for Y, a in zip(pump.particles.Y, pump.particles.a):
        ax.add_patch(plt.Circle((Y[0], Y[1]), a, color="tab:orange", alpha=0.8))
    ax.set_aspect("equal")
    ax.set_xlim(m2.X.min(), m2.X.max())
    ax.set_title(f"t = {pump.t:.3f} s,  Q = {pump.sim.ns.flux():.3f} um^3/s", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    plt.close(fig)
    return img
