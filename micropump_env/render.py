"""rgb_array frames: walls, particles, the drive force on each particle and the velocity field
in the plane x3 = 0. Both arrow kinds keep one scale through an episode (set by the pump's
physical scales, not by the frame's largest arrow), so frames can be compared and a fluid at
rest draws no arrows (and no warning)."""

from __future__ import annotations

import numpy as np

__all__ = ["FORCE_ARROW_A", "VELOCITY_ARROW_UM", "render_pump"]

VELOCITY_ARROW_UM = 1.0  # arrow length (um) of a fluid speed of a omega
FORCE_ARROW_A = 1.5  # arrow length (particle radii) of a drive force of the pump's force scale


def render_pump(pump, nx: int = 25, ny: int = 9) -> np.ndarray:
    """An RGB frame (H, W, 3) of ``pump``: its velocity in x3 = 0 (blue, ``VELOCITY_ARROW_UM``
    per a omega), particles (orange) and their drive forces (red, ``FORCE_ARROW_A`` radii per
    ``pump.force_scale``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    ops = pump.ops
    m2 = ops.mesh.mesh2d
    a = float(pump.cfg.a)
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
    u_ref = a * pump.omega / VELOCITY_ARROW_UM  # fixed: speed per um of arrow
    ax.quiver(pts[:, 0], pts[:, 1], u[0], u[1], color="tab:blue", scale_units="xy",
              angles="xy", scale=u_ref, width=0.003)
    Y = pump.particles.Y
    for Yi, ai in zip(Y, pump.particles.a):
        ax.add_patch(plt.Circle((Yi[0], Yi[1]), ai, color="tab:orange", alpha=0.8))
    F = pump.drive_forces()
    f_ref = pump.force_scale / (FORCE_ARROW_A * a)  # fixed: force per um of arrow
    ax.quiver(Y[:, 0], Y[:, 1], F[:, 0], F[:, 1], color="tab:red", scale_units="xy",
              angles="xy", scale=f_ref, width=0.006, zorder=3)
    ax.set_aspect("equal")
    ax.set_xlim(m2.X.min(), m2.X.max())
    ax.set_ylim(m2.Y.min() - 0.5, m2.Y.max() + 0.5)
    ax.set_title(f"t = {pump.t:.3f} s,  Q = {pump.sim.ns.flux():.3f} um^3/s  (blue: u, "
                 f"{VELOCITY_ARROW_UM:g} um per a omega; red: drive force, "
                 f"{FORCE_ARROW_A:g} a per {pump.force_scale:.3g})", fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    plt.close(fig)
    return img
