"""torch forms of the numba kernels in ``solvers.sem.kernels``: the same arithmetic as batched
tensor operations (differentiable by reverse mode, on any torch device).

``convective_load`` is the fused numba kernel's algorithm written as whole-batch products: the
free-node velocity is gathered to the element nodes (x3 by the gather matrix Qz, x1-x2 by an
index table with a zero row for wall nodes), the three reference derivatives are three batched
products with the 1D derivative matrix, and the weighted convection term is summed back onto
the free nodes by ``index_add`` (x1-x2) and Qz^T (x3). It keeps the element-sized
intermediates that the numba kernel avoids: on a GPU the few large products are what pays.
"""

from __future__ import annotations

__all__ = ["bdf_rhs", "convective_load", "kron3_apply", "projected"]


def convective_load(ops, u) -> tuple:
    """The assembled load -(u . grad) u of a stack of free-node fields ``u`` (B, 3, n2, nz)
    (um/s; a tensor) and the largest reference-space speed |u.grad r| + |u.grad s| +
    |u.grad t| of each field (B,) (1/s, for the CFL number), on ``ops``, the torch copy of an
    ``Operators`` (``solvers.backend.on_backend``)."""
    import torch

    B = u.shape[0]
    m2, mz = ops.mesh.mesh2d, ops.mesh.meshz
    n1, E2, Kz = ops.N + 1, m2.E, mz.K
    n2, _nz = ops.shape_u
    g = u @ ops.QzT  # (B, 3, n2, nlz): x3 gather
    g = torch.nn.functional.pad(g, (0, 0, 0, 1))  # row n2 is zero: the wall nodes
    U = g[:, :, ops.l2f2_padded].reshape(B, 3, E2, n1, n1, Kz, n1)
    D = ops.D_ref
    flat = U.reshape(-1, n1, n1 * Kz * n1)
    Ur_ = (D @ flat).reshape(U.shape)  # d/dr
    Us_ = (D @ U.reshape(-1, n1, Kz * n1)).reshape(U.shape)  # d/ds
    Ut_ = U @ ops.Dz_T  # d/dt (reference, in x3)
    gxr, gyr, gxs, gys = ops.metric_local
    Ur = U[:, 0] * gxr + U[:, 1] * gyr  # u . grad r, (B, E2, n1, n1, Kz, n1)
    Us = U[:, 0] * gxs + U[:, 1] * gys
    Ut = U[:, 2] * ops.dtdz_local
    speed = (Ur.abs() + Us.abs() + Ut.abs()).reshape(B, -1).amax(dim=1)
    adv = Ur[:, None] * Ur_ + Us[:, None] * Us_ + Ut[:, None] * Ut_
    local = -(adv * ops.mass_local).reshape(B * 3, E2 * n1 * n1, Kz * n1)
    out = torch.zeros(B * 3, n2 + 1, Kz * n1, dtype=u.dtype, device=u.device)
    out = out.index_add(1, ops.l2f2_padded, local)[:, :n2] @ ops.Qz
    return out.reshape(u.shape), speed



_ROWS = (slice(None), None, None, None)  # a per-flow coefficient against (B, 3, n2, nz)


def bdf_rhs(F, B, u, u_prev, Nc, N_prev, gp, b1, b2, h, e1, e2):
    """``kernels.bdf_rhs``: F + B (b1 u + b2 u_prev) / h + (e1 Nc + e2 N_prev) + gp, the
    coefficients per flow (B,)."""
    x = _ROWS
    rhs = F + B[None] * ((b1[x] * u + b2[x] * u_prev) / h[x])
    return rhs + (e1[x] * Nc + e2[x] * N_prev) + gp


def projected(u_star, gdp, h2, B, gp) -> tuple:
    """``kernels.projected``: u* + D^T dp / (h2 B) and gp + D^T dp."""
    return u_star + gdp / (h2[_ROWS] * B[None, None]), gp + gdp


def kron3_apply(F, Ax, Ay, Az):
    """``kernels.kron3_apply`` of a tensor: each factor as one large product (measured 6x
    faster at B = 64 than broadcast products, which torch runs as m nx small ones)."""
    m, nx, ny, nz = F.shape
    a, b, c = Ax.shape[1], Ay.shape[1], Az.shape[1]
    G = (F.reshape(-1, nz) @ Az).reshape(m, nx, ny, c)
    H = (G.transpose(2, 3).reshape(-1, ny) @ Ay).reshape(m, nx, c, b).transpose(2, 3)
    out = Ax.T @ H.permute(1, 0, 2, 3).reshape(nx, -1)  # (a, m b c)
    return out.reshape(a, m, b, c).permute(1, 0, 2, 3)
