"""Thermal fluctuations of the fluid: the random stress of fluctuating hydrodynamics as a load
on the spectral-element mesh, with the covariance of the discrete viscous operator exactly.

Landau-Lifshitz: the momentum equation (per unit density, rho = 1) gains div Sigma with
<Sigma_ij(x, t) Sigma_kl(x', t')> = 2 kT nu delta_ik delta_jl delta(x - x') delta(t - t')
(kT the thermal energy per unit density, um^5/s^2). Discretized, the load of one time step dt
is the weak form of that divergence on the velocity basis,

    L = (2 kT nu / dt)^(1/2) G^T xi,      cov(L) = (2 kT nu / dt) G^T G = (2 kT nu / dt) A,

with xi independent standard normals at the quadrature points and G the gradient at those
points times the square root of the quadrature weight: G^T G is exactly the stiffness A that
the viscous operator uses (``Operators.stiffness``). The mesh is an extrusion, A = A2 (x) Bz +
B2 (x) Az, so G has two parts:

    x1-x2 part: G2 (x) Bz^(1/2),  G2 = W2^(1/2) [d/dx1; d/dx2] Q2    (the 2D element points x
                                                                    the free x3 nodes)
    x3 part:    B2^(1/2) (x) Gz,  Gz = Wz^(1/2) d/dx3 Qz            (the free x1-x2 nodes x
                                                                    the x3 element points)

(W2 = GLL weights x Jacobian on every element point, Q2 the gather from free nodes, B2 and Bz
the diagonal assembled masses). G2^T G2 = A2 and Gz^T Gz = Az hold to round-off on any
isoparametric x1-x2 mesh (box or lobed), so cov(L) = (2 kT nu / dt) A exactly. Walls: the
free nodes only (no-slip velocity is not a degree of freedom); a constant velocity has G = 0.

On box meshes the x1-x2 factor splits once more, A2 = Ax (x) By + Bx (x) Ay, and G becomes three
Kronecker products of 1D factors, Gx (x) By^(1/2) (x) Bz^(1/2) and its two permutations
(``tensor=True``). Each 1D factor G_d (element points x free nodes) is then replaced by R_d from
its thin QR factorization G_d = Q_d R_d: G_d^T xi = R_d^T (Q_d^T xi), and Q_d^T xi is exactly a
vector of independent standard normals (Q_d has orthonormal columns), so R_d^T eta draws the
same distribution from one normal per free node instead of one per element point. On the pump
channel that is 33,264 normals per load instead of 53,640, and the products are small and dense
(measured 5x faster than the sparse one).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .mesh import Mesh1D
from .operators import Operators
from .quadrature import element_basis

__all__ = ["StochasticStress", "check_kT", "line_gradient", "noise_scale", "stochastic_stress"]

_CACHE: dict = {}


class StochasticStress:
    """The random-stress load of one mesh: ``load(xi)`` = G^T xi for standard-normal ``xi``,
    ``gradient(u)`` = G u (its adjoint), ``sample(rngs, scale)`` draws it."""

    def __init__(self, ops: Operators) -> None:
        self.ops = ops
        m2, mz = ops.mesh.mesh2d, ops.mesh.meshz
        N, E = m2.N, m2.E
        n1 = N + 1
        b = element_basis(N)
        w, D = b["w"], b["D"]
        n2, nz = ops.shape_u
        # x1-x2 part: gradient at every element GLL point, times sqrt(w_a w_b J)
        sw = np.sqrt(w[:, None] * w[None, :] * m2.jac)  # (E, n1, n1)
        J = m2.jac
        gxr, gxs = m2.ys / J, -m2.yr / J  # d/dx1 = gxr d_r + gxs d_s
        gyr, gys = -m2.xs / J, m2.xr / J
        I1 = np.eye(n1)
        Dr = np.einsum("ia,jb->ijab", D, I1).reshape(n1 * n1, n1 * n1)
        Ds = np.einsum("ia,jb->ijab", I1, D).reshape(n1 * n1, n1 * n1)
        P2 = E * n1 * n1
        l2f = m2.l2f.reshape(E, n1 * n1)
        rows = np.arange(P2).reshape(E, n1 * n1, 1).repeat(n1 * n1, axis=2)
        cols = np.repeat(l2f[:, None, :], n1 * n1, axis=1)
        blocks = []
        for gr, gs in ((gxr, gxs), (gyr, gys)):
            s = (sw * gr).reshape(E, -1, 1), (sw * gs).reshape(E, -1, 1)
            vals = s[0] * Dr[None] + s[1] * Ds[None]  # (E, pts, nodes)
            keep = cols >= 0
            blocks.append(sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(P2, n2)))
        self.G2 = sp.vstack(blocks).tocsr()  # (2 P2, n2)
        self.G2T = self.G2.T.tocsr()
        self.Gz = line_gradient(mz)
        Pz = self.Gz.shape[0]
        self.sqrt_Bz = np.sqrt(ops.oz.B)
        self.sqrt_B2 = np.sqrt(ops.o2.B)
        self.n_xy = 2 * P2 * 3 * nz  # normals per field: x1-x2 part (3 components)
        self.n_z = 3 * n2 * Pz  # x3 part
        self.shape_xy = (2 * P2, 3 * nz)
        self.shape_z = (3, n2, Pz)
        self.tensor = ops.tensor is not None
        if self.tensor:  # box: three Kronecker terms (module docstring)
            ox, oy = ops.tensor
            # R of the thin QR of each 1D gradient factor: R^T R = G^T G (module docstring)
            self._G = tuple(np.linalg.qr(line_gradient(m), mode="r")
                            for m in (ox.mesh, oy.mesh, mz))
            self._sqrtB = (np.sqrt(ox.B), np.sqrt(oy.B), self.sqrt_Bz)
            self._uk = (ox.n_free, oy.n_free, ops.oz.n_free)
            self.tensor_shapes = [tuple(self._G[d].shape[0] if d == e else self._uk[e]
                                  for e in range(3)) for d in range(3)]
            self._sizes = [3 * int(np.prod(sh)) for sh in self.tensor_shapes]

    @property
    def n_normals(self) -> int:
        """Standard normals one load needs (all three components)."""
        return sum(self._sizes) if self.tensor else self.n_xy + self.n_z

    def load_tensor(self, xi: list[np.ndarray]) -> np.ndarray:
        """The load on a box mesh, sum_d (R_d^T in direction d, B^(1/2) in the others) xi[d],
        for a stack of M = 3 m component draws, ``xi[d]`` of shape (M, *``tensor_shapes[d]``):
        -> (m, 3, n2, nz)."""
        (Gx, Gy, Gz), (bx, by, bz) = self._G, self._sqrtB
        nx, ny, nz = self._uk
        M = xi[0].shape[0]
        out = (Gx.T @ xi[0].reshape(M, -1, ny * nz)).reshape(M, nx, ny, nz) \
            * (by[:, None] * bz[None, :])
        out += (Gy.T @ xi[1].reshape(M * nx, -1, nz)).reshape(M, nx, ny, nz) \
            * (bx[:, None, None] * bz[None, None, :])
        out += (xi[2] @ Gz) * (bx[:, None, None] * by[None, :, None])
        return out.reshape(-1, 3, nx * ny, nz)

    def gradient_tensor(self, u: np.ndarray) -> list[np.ndarray]:
        """The adjoint of ``load_tensor`` for u (3, n2, nz), its three parts (their squares
        sum to u^T A u)."""
        (Gx, Gy, Gz), (bx, by, bz) = self._G, self._sqrtB
        nx, ny, nz = self._uk
        U = u.reshape(3, nx, ny, nz)
        g0 = (Gx @ (U * (by[:, None] * bz)).reshape(3, nx, ny * nz)).reshape(3, -1, ny, nz)
        g1 = Gy @ (U * (bx[:, None, None] * bz)).reshape(3 * nx, ny, nz)
        g2 = (U * (bx[:, None, None] * by[:, None])) @ Gz.T
        return [g0, g1.reshape(3, nx, -1, nz), g2]

    def load(self, xi_xy: np.ndarray, xi_z: np.ndarray) -> np.ndarray:
        """G^T xi for a stack of m draws: ``xi_xy`` (m, 2 P2, 3 nz), ``xi_z`` (m, 3, n2, Pz)
        -> (m, 3, n2, nz)."""
        m = xi_xy.shape[0]
        n2, nz = self.ops.shape_u
        X = xi_xy.transpose(1, 0, 2).reshape(self.shape_xy[0], m * 3 * nz)
        Lxy = (self.G2T @ X).reshape(n2, m, 3, nz).transpose(1, 2, 0, 3) * self.sqrt_Bz
        Lz = (xi_z @ self.Gz) * self.sqrt_B2[:, None]
        return Lxy + Lz

    def gradient(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """G u for velocity u (3, n2, nz): the (2 P2, 3 nz) and (3, n2, Pz) parts, the adjoint
        of ``load`` (|G u|^2 = sum_c u_c^T A u_c)."""
        n2, nz = self.ops.shape_u
        gxy = (self.G2 @ (u * self.sqrt_Bz).transpose(1, 0, 2).reshape(n2, 3 * nz))
        gz = (u * self.sqrt_B2[:, None]) @ self.Gz.T
        return gxy, gz

    def sample(self, rngs: list, scale: float) -> np.ndarray:
        """``scale`` G^T xi for one draw per generator of ``rngs`` (m,): (m, 3, n2, nz). Each
        generator draws its own xi (x1-x2 part first, then x3), so a pump's noise does not
        depend on the others in a batch."""
        m = len(rngs)
        if self.tensor:
            xi = [np.empty((m, 3, *sh)) for sh in self.tensor_shapes]
            for i, rng in enumerate(rngs):
                for part in xi:
                    rng.standard_normal(out=part[i])
            return scale * self.load_tensor([x.reshape(3 * m, *x.shape[2:]) for x in xi])
        xi_xy = np.empty((m, *self.shape_xy))
        xi_z = np.empty((m, *self.shape_z))
        for i, rng in enumerate(rngs):
            rng.standard_normal(out=xi_xy[i])
            rng.standard_normal(out=xi_z[i])
        return scale * self.load(xi_xy, xi_z)


def line_gradient(m: Mesh1D) -> np.ndarray:
    """(K (N+1), n_free): d/dx at every element GLL point of a 1D mesh, times the square root
    of the point's weight w_c jac_k, from the free nodes: G^T G is the 1D stiffness."""
    b = element_basis(m.N)
    w, D = b["w"], b["D"]
    n1 = m.N + 1
    G = np.zeros((m.K * n1, m.n_free))
    for k in range(m.K):
        blk = np.sqrt(w * m.jac[k])[:, None] * D / m.jac[k]  # (points, nodes)
        for c in range(n1):
            f = m.l2f[k, c]
            if f >= 0:
                G[k * n1:(k + 1) * n1, f] += blk[:, c]
    return G


def stochastic_stress(ops: Operators) -> StochasticStress:
    """The ``StochasticStress`` of ``ops``' mesh, built once."""
    key = ops.key
    s = _CACHE.get(key)
    if s is None or s.ops is not ops:
        s = StochasticStress(ops)
        _CACHE[key] = s
    return s


def noise_scale(kT: float, nu: float, dt: float) -> float:
    """(2 kT nu / dt)^(1/2): the factor of G^T xi in one step's load."""
    return float(np.sqrt(2.0 * kT * nu / dt))


def check_kT(kT) -> float:
    """``kT`` as a float, or ValueError unless it is a finite number >= 0."""
    try:
        val = float(kT)
    except (TypeError, ValueError):
        raise ValueError(f"kT={kT!r}: the thermal energy per unit density must be a finite "
                         "number >= 0 (um^5/s^2)") from None
    if isinstance(kT, bool) or not (np.isfinite(val) and val >= 0):
        raise ValueError(f"kT={kT!r}: the thermal energy per unit density must be a finite "
                         "number >= 0 (um^5/s^2)")
    return val
