"""torch forms of the numba kernels of ``solvers.fcm.kernels``: the same laws on tensors of the
whole batch at once, differentiable in the positions (and in the trap stiffness, the stations
and the radii). torch is imported by the caller: this module is reached only on the torch
backend (``solvers.backend``).

Differences from the numba kernels, both below round-off: the Gaussians have no eight-sigma
cut-off (its terms are 1.3e-14 of the peak), so the envelope factors are smooth in the centres;
the contact laws are evaluated for every pair and masked, not looped over.
"""

from __future__ import annotations

import math

import torch

__all__ = ["line_factors", "lobed_wall_distance", "plane_wall_distance",
           "trap_and_contact_batch", "wall_distance"]


def minimum_image(d: torch.Tensor, period: torch.Tensor) -> torch.Tensor:
    """``d`` (..., 3) brought to the periodic image nearest zero where ``period`` (3,) > 0."""
    L = torch.where(period > 0, period, torch.ones_like(period))
    return torch.where(period > 0, d - L * torch.round(d / L), d)


def line_factors(x: torch.Tensor, c: torch.Tensor, s1: torch.Tensor, s2: torch.Tensor,
                 period: float, images: int) -> torch.Tensor:
    """(len(x), len(c), 3): g1, g2 and g2' at the nodes x of 1D Gaussians centred at c with
    widths s1 and s2, summed over the periodic images -images..images (period L)."""
    k = torch.arange(-images, images + 1, dtype=x.dtype, device=x.device)
    d = x[:, None, None] - c[None, :, None] - period * k  # (nx, P, images)
    g1 = torch.exp(-0.5 * (d / s1[:, None]) ** 2) / torch.sqrt(2 * math.pi * s1 ** 2)[:, None]
    e2 = torch.exp(-0.5 * (d / s2[:, None]) ** 2) / torch.sqrt(2 * math.pi * s2 ** 2)[:, None]
    return torch.stack([g1.sum(-1), e2.sum(-1), (-d / s2[:, None] ** 2 * e2).sum(-1)], dim=-1)


def plane_wall_distance(Y: torch.Tensor, axes: torch.Tensor, pos: torch.Tensor,
                        sign: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance of points Y (..., 3) to the nearest plane wall and its inward normal (...,
    3); inf and 0 without walls."""
    if axes.numel() == 0:
        return (torch.full(Y.shape[:-1], math.inf, dtype=Y.dtype, device=Y.device),
                torch.zeros_like(Y))
    dw = (Y[..., axes] - pos) * sign  # (..., walls)
    d, w = dw.min(dim=-1)
    nrm = torch.zeros_like(Y).scatter(-1, axes[w][..., None], sign[w][..., None])
    return d, nrm


def lobed_wall_distance(Y: torch.Tensor, W2: float, cavities: tuple
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance of points Y (..., 3) to the curved x2 wall of a lobed channel (the gear
    pump's: the planes x2 = +-W2/2 united with the discs ``cavities``, (xc, yc, R) each, in
    x1-x2; ``solvers.sem.geometry.lobed_mesh``) and its inward normal (..., 3), by the law of
    ``solvers.sem.geometry.wall_distance``: the largest of the distances inside the planes and
    inside each disc (the first disc of equal ones). Differentiable in Y; at a lobe centre
    itself the disc's normal is 0, as there."""
    y = Y[..., 1]
    d = W2 / 2 - torch.abs(y)
    zero = torch.zeros_like(y)
    nrm = torch.stack([zero, -torch.sign(y), zero], dim=-1)
    for xc, yc, R in cavities:
        rx, ry = Y[..., 0] - xc, Y[..., 1] - yc
        centre = (rx == 0) & (ry == 0)  # a safe hypot: no NaN gradient at the centre
        rho = torch.where(centre, zero, torch.hypot(torch.where(centre, 1.0, rx), ry))
        dd = R - rho
        better = dd > d
        d = torch.where(better, dd, d)
        den = torch.where(centre, 1e-300, rho)
        nn = torch.stack([-rx / den, -ry / den, zero], dim=-1)
        nrm = torch.where(better[..., None], nn, nrm)
    return d, nrm


def wall_distance(Y: torch.Tensor, planes: tuple, lobes: tuple | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance of points Y (..., 3) to the nearest wall and its inward normal: the plane
    walls ``planes`` (axes, positions, signs; ``plane_wall_distance``) and, for a lobed
    channel, its curved x2 wall ``lobes`` = (W2, cavities) (``lobed_wall_distance``); the
    first of equally near walls, planes before the lobed wall, as the numpy law."""
    d, nrm = plane_wall_distance(Y, *planes)
    if lobes is None:
        return d, nrm
    dl, nl = lobed_wall_distance(Y, *lobes)
    nearer = dl < d
    return torch.where(nearer, dl, d), torch.where(nearer[..., None], nl, nrm)


def trap_and_contact_batch(Y: torch.Tensor, a: torch.Tensor, stations: torch.Tensor,
                           trap_k: torch.Tensor, trap_mask: torch.Tensor, period: torch.Tensor,
                           contact: bool, F_c: float, xi: float, bonded: torch.Tensor,
                           d: torch.Tensor, nrm: torch.Tensor) -> torch.Tensor:
    """Trap springs plus particle-particle and particle-wall contact forces (B, Np, 3) of B
    particle sets (the laws of ``solvers.fcm.forces``; arguments as the numba kernel's)."""
    F = -trap_k[..., None] * minimum_image(Y - stations, period) * trap_mask
    if not contact:
        return F
    n = Y.shape[1]
    rij = minimum_image(Y[:, :, None, :] - Y[:, None, :, :], period)  # (B, Np, Np, 3)
    eye = torch.eye(n, dtype=torch.bool, device=Y.device)
    r = torch.sqrt(torch.where(eye, torch.ones_like(rij[..., 0]), (rij ** 2).sum(-1)))
    sum_a = a[:, None] + a[None, :]
    rc = sum_a * (1 + xi)
    near = (r < rc) & ~eye & ~bonded
    s = (rc ** 2 - r ** 2) / (rc ** 2 - sum_a ** 2)
    f = torch.where(near, F_c * s ** 2 / r, torch.zeros_like(r))
    F = F + (f[..., None] * rij).sum(2)
    dc = a * (1 + xi)
    sw = torch.clamp((dc ** 2 - d ** 2) / (dc ** 2 - a ** 2), min=0.0)
    fw = torch.where(d < dc, F_c * sw ** 2, torch.zeros_like(d))
    return F + fw[..., None] * nrm
