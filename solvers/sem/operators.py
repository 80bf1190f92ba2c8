"""Assembled spectral-element operators on an extruded mesh (PN-PN-2).

Velocity: continuous, GLL nodes of order N, free (non-wall) nodes only; a component is an array
of shape ``(n2, nz)`` = (free x1-x2 nodes, free x3 nodes). Pressure: discontinuous, Lagrange basis
on the (N-1)^3 Gauss points of each element, shape ``(np2, npz)``.

Everything 3D is a Kronecker product of x1-x2 and x3 factors (the mesh is an extrusion):

- mass        B = B2 (x) Bz                          (diagonal, GLL quadrature)
- stiffness   A = A2 (x) Bz + B2 (x) Az
- divergence  D = [D2x (x) Jz, D2y (x) Jz, J2 (x) Dz]  (weak: (q, div v))
- pressure    E = D B^-1 D^T = E2 (x) Mz + M2 (x) Ez

The divergence is integrated exactly (Gauss rules of ceil((3N-2)/2) points in x1-x2 and N in x3),
so D^T 1 = 0 holds on curved elements too: a discretely divergence-free field carries exactly the
same flux through every element-boundary cross-section, and constants are the exact null space of E.
"""

from __future__ import annotations

import hashlib

import numpy as np
import scipy.sparse as sp

from ..backend import namespace
from .kernels import Kron3, convective_load, gather_rows, kron3_apply, scatter_add_rows
from .mesh import ExtrudedMesh, Mesh1D, Mesh2D
from .quadrature import derivative_matrix, element_basis, gauss, interpolation_matrix

__all__ = ["Operators", "Operators1D", "Operators2D", "kron3_apply"]


def _assemble(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape: tuple[int, int]
              ) -> sp.csr_matrix:
    rows, cols, vals = rows.ravel(), cols.ravel(), vals.ravel()
    keep = (rows >= 0) & (cols >= 0)
    return sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=shape)


def _gather(l2f: np.ndarray, n_free: int) -> sp.csr_matrix:
    """Sparse (local nodes x free nodes) 0/1 matrix: local values = Q @ free values."""
    l2f = l2f.ravel()
    rows = np.arange(l2f.size)
    keep = l2f >= 0
    return sp.csr_matrix((np.ones(int(keep.sum())), (rows[keep], l2f[keep])),
                         shape=(l2f.size, n_free))


class Operators1D:
    """x3 factors on the free nodes of a ``Mesh1D`` (small, dense)."""

    def __init__(self, mz: Mesh1D) -> None:
        N = mz.N
        b = element_basis(N)
        w, D = b["w"], b["D"]
        zq, wq = gauss(N)  # exact for q (deg N-2) times v (deg N)
        zp = b["zg"]
        Iv = interpolation_matrix(b["z"], zq)
        Ip = interpolation_matrix(zp, zq)
        K, nf, npz = mz.K, mz.n_free, mz.K * (N - 1)
        self.mesh = mz
        self.Q = _gather(mz.l2f, nf)
        jac = mz.jac
        self.mass_local = (w[None, :] * jac[:, None])  # (K, N+1)
        self.B = self.Q.T @ self.mass_local.ravel()
        Ae = (D.T * w) @ D  # reference stiffness
        Ae = Ae[None] / jac[:, None, None]
        l2f = mz.l2f
        r = np.repeat(l2f[:, :, None], N + 1, axis=2)
        c = np.repeat(l2f[:, None, :], N + 1, axis=1)
        self.A = _assemble(r, c, Ae, (nf, nf)).toarray()
        Je = np.einsum("m,mp,ma->pa", wq, Ip, Iv)[None] * jac[:, None, None]
        De = np.einsum("m,mp,ma->pa", wq, Ip, Iv @ D)[None].repeat(K, axis=0)
        prow = (np.arange(K)[:, None] * (N - 1) + np.arange(N - 1)[None, :])
        pr = np.repeat(prow[:, :, None], N + 1, axis=2)
        pc = np.repeat(l2f[:, None, :], N - 1, axis=1)
        self.J = _assemble(pr, pc, Je, (npz, nf)).toarray()
        self.Dw = _assemble(pr, pc, De, (npz, nf)).toarray()
        self.mass_p = (b["wg"][None, :] * jac[:, None]).ravel()  # Gauss-point pressure mass
        Binv = 1.0 / self.B
        self.Mp = (self.J * Binv) @ self.J.T
        self.Ep = (self.Dw * Binv) @ self.Dw.T
        self.deriv_local = D[None] / jac[:, None, None]  # d/dx3 on each element's nodes
        self.n_free, self.n_p = nf, npz


class Operators2D:
    """x1-x2 factors on the free nodes of a ``Mesh2D`` (sparse)."""

    def __init__(self, m2: Mesh2D) -> None:
        N, E = m2.N, m2.E
        b = element_basis(N)
        w, D = b["w"], b["D"]
        self.mesh = m2
        nf = m2.n_free
        self.Q = _gather(m2.l2f, nf)
        self.B = self.Q.T @ m2.mass.ravel()
        # stiffness: grad phi = (1/J)[ys d_r - yr d_s, -xs d_r + xr d_s]
        W = w[:, None] * w[None, :]
        J = m2.jac
        grr = W * (m2.ys**2 + m2.xs**2) / J
        gss = W * (m2.yr**2 + m2.xr**2) / J
        grs = -W * (m2.ys * m2.yr + m2.xs * m2.xr) / J
        n1 = N + 1
        I1 = np.eye(n1)
        Dr = np.einsum("ia,jb->ijab", D, I1).reshape(n1 * n1, n1 * n1)
        Ds = np.einsum("ia,jb->ijab", I1, D).reshape(n1 * n1, n1 * n1)
        g = lambda a: a.reshape(E, -1, 1)  # noqa: E731
        DrT, DsT = Dr.T, Ds.T
        Ae = (DrT @ (g(grr) * Dr) + DsT @ (g(gss) * Ds) + DrT @ (g(grs) * Ds)
              + DsT @ (g(grs) * Dr))
        l2f = m2.l2f.reshape(E, -1)
        nl = n1 * n1
        rows = np.repeat(l2f[:, :, None], nl, axis=2)
        cols = np.repeat(l2f[:, None, :], nl, axis=1)
        self.A = _assemble(rows, cols, Ae, (nf, nf))
        # divergence factors, integrated exactly with M Gauss points per direction
        M = int(np.ceil((3 * N - 2) / 2))
        zq, wq = gauss(M)
        Iv = interpolation_matrix(b["z"], zq)
        Dv = Iv @ D
        Ip = interpolation_matrix(b["zg"], zq)
        at = lambda f: np.einsum("ma,nb,eab->emn", Iv, Iv, f)  # noqa: E731
        xr, xs, yr, ys = at(m2.xr), at(m2.xs), at(m2.yr), at(m2.ys)
        Wq = wq[:, None] * wq[None, :]
        jq = (xr * ys - xs * yr) * Wq
        opt = {"optimize": True}
        D2x = (np.einsum("mp,nq,emn,ma,nb->epqab", Ip, Ip, ys * Wq, Dv, Iv, **opt)
               - np.einsum("mp,nq,emn,ma,nb->epqab", Ip, Ip, yr * Wq, Iv, Dv, **opt))
        D2y = (np.einsum("mp,nq,emn,ma,nb->epqab", Ip, Ip, xr * Wq, Iv, Dv, **opt)
               - np.einsum("mp,nq,emn,ma,nb->epqab", Ip, Ip, xs * Wq, Dv, Iv, **opt))
        J2 = np.einsum("mp,nq,emn,ma,nb->epqab", Ip, Ip, jq, Iv, Iv, **opt)
        npl = (N - 1) ** 2
        n_p = E * npl
        prow = np.arange(n_p).reshape(E, npl)
        pr = np.repeat(prow[:, :, None], nl, axis=2)
        pc = np.repeat(l2f[:, None, :], npl, axis=1)
        shape = (n_p, nf)
        self.Dx = _assemble(pr, pc, D2x.reshape(E, npl, nl), shape)
        self.Dy = _assemble(pr, pc, D2y.reshape(E, npl, nl), shape)
        self.J = _assemble(pr, pc, J2.reshape(E, npl, nl), shape)
        self.mass_p = m2.mass_g.ravel()  # Gauss-point pressure mass (diagonal approximation)
        Binv = sp.diags(1.0 / self.B)
        self.Ep = (self.Dx @ Binv @ self.Dx.T + self.Dy @ Binv @ self.Dy.T).tocsc()
        self.Mp = (self.J @ Binv @ self.J.T).tocsc()
        self.n_free, self.n_p = nf, n_p
        # local derivative metric (at GLL points)
        self.D = D


def _tensor_factors(ops: Operators) -> tuple[Operators1D, Operators1D] | None:
    """1D factors in x1 and x2 if the x1-x2 mesh is a tensor product, else None."""
    m2 = ops.mesh.mesh2d
    if not (np.allclose(m2.X, m2.X[:, :1], rtol=0, atol=1e-13)
            and np.allclose(m2.Y, m2.Y[:1, :], rtol=0, atol=1e-13)):
        return None
    N = m2.N
    bx, by = m2.X[::N, 0], m2.Y[0, ::N]
    mx, my = Mesh1D(bx, N, m2.periodic[0]), Mesh1D(by, N, m2.periodic[1])
    # the nodes must be the affine GLL nodes of those elements (no custom x1_nodes)
    x_nodes = np.concatenate([mx.x_local[:, :-1].ravel(), [bx[-1]]])
    if not np.allclose(x_nodes, m2.X[:, 0], rtol=0, atol=1e-12):
        return None
    return Operators1D(mx), Operators1D(my)


def _sparse_left(A: sp.spmatrix, X: np.ndarray) -> np.ndarray:
    """A @ X[k] for every k of a stack X (m, n, c), as one sparse product: (m, r, c)."""
    m, n, c = X.shape
    Y = A @ X.transpose(1, 0, 2).reshape(n, m * c)
    return Y.reshape(A.shape[0], m, c).transpose(1, 0, 2)


def _dense_left(A, X):
    """A @ X[k] for every k of a stack X (m, n, c), A dense (a torch copy's factor)."""
    return A @ X


def _fingerprint(mesh: ExtrudedMesh) -> str:
    h = hashlib.sha1()
    m2, mz = mesh.mesh2d, mesh.meshz
    for arr in (m2.X, m2.Y, mz.breakpoints):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(repr((m2.N, m2.periodic, mz.periodic)).encode())
    return h.hexdigest()


class Operators:
    """All 3D operators of an ``ExtrudedMesh``. Fields: velocity ``u`` of shape
    ``(3, n2, nz)`` on free nodes, pressure ``p`` of shape ``(np2, npz)``."""

    # the arrays a torch copy needs (``solvers.backend.on_backend``): the masses and the box
    # meshes' 1D factors and pressure orderings
    BACKEND_ATTRIBUTES = ("B", "mass_p", "kron_index", "kron_inverse", "_fx", "_fy", "_fz",
                          "_div_k", "_grad_k",
                          # and what the torch convection kernel (kernels_torch) reads
                          "Qz", "QzT", "l2f2_padded", "D_ref", "Dz_T", "metric_local",
                          "dtdz_local", "mass_local")

    def __init__(self, mesh: ExtrudedMesh) -> None:
        self.mesh = mesh
        self.o2 = Operators2D(mesh.mesh2d)
        self.oz = Operators1D(mesh.meshz)
        self.key = _fingerprint(mesh)
        self.N = mesh.N
        self.shape_u = (self.o2.n_free, self.oz.n_free)
        self.shape_p = (self.o2.n_p, self.oz.n_p)
        self.B = np.outer(self.o2.B, self.oz.B)
        self.mass_p = np.outer(self.o2.mass_p, self.oz.mass_p)
        m2, _mz = mesh.mesh2d, mesh.meshz
        self.fully_periodic = all(mesh.periodic)
        self.mass_local = np.einsum("eab,kc->eabkc", m2.mass, self.oz.mass_local)
        self.Qz = self.oz.Q.toarray()
        self.QzT = np.ascontiguousarray(self.Qz.T)
        self._nlz = self.Qz.shape[0]
        self.o2.QT = self.o2.Q.T.tocsr()
        self._l2f2 = np.ascontiguousarray(mesh.mesh2d.l2f.ravel().astype(np.int64))
        self._lz2f = np.ascontiguousarray(mesh.meshz.l2f.ravel().astype(np.int64))
        self._mass_local_c = np.ascontiguousarray(self.mass_local)
        self._setup_tensor()
        self._setup_div()
        ext = (slice(None), slice(None), slice(None), None, None)
        J = m2.jac[ext]
        # d/dx1 = (ys d_r - yr d_s)/J, d/dx2 = (-xs d_r + xr d_s)/J at the GLL points
        self._gxr, self._gxs = m2.ys[ext] / J, -m2.yr[ext] / J
        self._gyr, self._gys = -m2.xs[ext] / J, m2.xr[ext] / J
        self._Dz_T = np.ascontiguousarray(self.o2.D.T)
        self._dtdz = (1.0 / mesh.meshz.jac)[:, None]  # dt/dx3 per x3 element, as (Kz, 1)
        self._metric_c = tuple(np.ascontiguousarray(g[:, :, :, 0, 0]) for g in
                               (self._gxr, self._gyr, self._gxs, self._gys))
        self._dtdz_c = np.ascontiguousarray(1.0 / mesh.meshz.jac)
        # the torch kernel's tables: element nodes -> free nodes with the walls at row n2 (a
        # zero row), the reference derivative, the metric at the element GLL points
        self.l2f2_padded = np.where(self._l2f2 < 0, self.shape_u[0], self._l2f2)
        self.D_ref, self.Dz_T, self.dtdz_local = self.o2.D, self._Dz_T, self._dtdz
        self.metric_local = (self._gxr, self._gyr, self._gxs, self._gys)

    def on_converted(self) -> None:
        """A torch copy: its convection kernel, and on a curved (not box) mesh the 2D weak
        divergence factors Dx, Dy, J as dense matrices (torch has no product with scipy's
        sparse ones; n_p2 x n2 entries each) and the x3 factors, for ``divergence`` /
        ``divergence_T``."""
        self.convective_load = self._convective_load_torch
        if self.tensor is not None:
            return
        bk, o2, oz = self.backend, self.o2, self.oz
        self._div2 = tuple(bk.asarray(np.asarray(M.toarray() if sp.issparse(M) else M))
                           for M in (o2.Dx, o2.Dy, o2.J))
        self._divz = tuple(bk.asarray(np.asarray(M)) for M in (oz.J, oz.Dw))
        self._left = _dense_left

    def _setup_div(self) -> None:
        """The curved mesh's divergence factors: sparse 2D (Dx, Dy, J) and dense x3 (J, Dw),
        with the product that applies a 2D factor to a stack (``_sparse_left``)."""
        o2, oz = self.o2, self.oz
        self._div2, self._divz, self._left = (o2.Dx, o2.Dy, o2.J), (oz.J, oz.Dw), _sparse_left

    def _setup_tensor(self) -> None:
        """On box meshes keep the 1D factors in x1 and x2: divergence and gradient become three
        small dense products per component instead of sparse products."""
        self.tensor = _tensor_factors(self)
        if self.tensor is None:
            return
        ox, oy = self.tensor
        m2 = self.mesh.mesh2d
        n = m2.N - 1
        # 2D pressure index e*(N-1)^2 + i*(N-1) + j (e = ex*Ky + ey) -> kron (ex, i, ey, j)
        e, i, j = np.meshgrid(np.arange(m2.E), np.arange(n), np.arange(n), indexing="ij")
        ex, ey = np.divmod(e, m2.Ky)
        self.kron_index = ((ex * n + i) * (m2.Ky * n) + ey * n + j).ravel()
        self.kron_inverse = np.argsort(self.kron_index)
        self._pk = (ox.n_p, oy.n_p, self.oz.n_p)
        self._uk = (ox.n_free, oy.n_free, self.oz.n_free)
        T = np.ascontiguousarray
        self._fx = (T(ox.Dw.T), T(ox.J.T), T(ox.Dw), T(ox.J))
        self._fy = (T(oy.Dw.T), T(oy.J.T), T(oy.Dw), T(oy.J))
        self._fz = (T(self.oz.Dw.T), T(self.oz.J.T), T(self.oz.Dw), T(self.oz.J))
        (DxT, JxT, Dx, Jx), (DyT, JyT, Dy, Jy), (DzT, JzT, Dz, Jz) = self._fx, self._fy, self._fz
        # the divergence's three terms (d/dx1 u1, ...) and the pressure gradient's components
        self._div_k = (Kron3(DxT, JyT, JzT), Kron3(JxT, DyT, JzT), Kron3(JxT, JyT, DzT))
        self._grad_k = (Kron3(Dx, Jy, Jz), Kron3(Jx, Dy, Jz), Kron3(Jx, Jy, Dz))

    def to_kron(self, p: np.ndarray) -> np.ndarray:
        """Pressure (..., np2, npz) in element order -> (..., npx, npy, npz) in tensor order
        (box meshes)."""
        return p[..., self.kron_inverse, :].reshape(*p.shape[:-2], *self._pk)

    def from_kron(self, q: np.ndarray) -> np.ndarray:
        """The inverse of ``to_kron``."""
        lead = q.shape[:-3]
        return q.reshape(*lead, self._pk[0] * self._pk[1], self._pk[2])[..., self.kron_index, :]

    # -- basic algebra ---------------------------------------------------------------------
    def zeros_u(self) -> np.ndarray:
        return np.zeros((3, *self.shape_u))

    def zeros_p(self) -> np.ndarray:
        return np.zeros(self.shape_p)

    def stiffness(self, u: np.ndarray) -> np.ndarray:
        """A u for a scalar field ``(n2, nz)`` or a stack ``(..., n2, nz)``."""
        o2, oz = self.o2, self.oz
        flat = u.reshape(-1, *self.shape_u)
        out = np.empty_like(flat)
        for i, f in enumerate(flat):
            out[i] = (o2.A @ f) * oz.B[None, :] + o2.B[:, None] * (f @ oz.A.T)
        return out.reshape(u.shape)

    def divergence(self, u: np.ndarray) -> np.ndarray:
        """Weak divergence D u: ``(q_k, div u)`` for every pressure basis function; ``u`` of
        shape (3, n2, nz) or a stack (..., 3, n2, nz)."""
        lead = u.shape[:-3]
        if self.tensor is not None:
            k1, k2, k3 = self._div_k
            U = u.reshape(-1, 3, *self._uk)
            q = k1(U[:, 0]) + k2(U[:, 1]) + k3(U[:, 2])
            return self.from_kron(q).reshape(*lead, *self.shape_p)
        U = u.reshape(-1, 3, *self.shape_u)
        (Dx, Dy, J2), (Jz, Dwz), left = self._div2, self._divz, self._left
        q = (left(Dx, U[:, 0]) + left(Dy, U[:, 1])) @ Jz.T + left(J2, U[:, 2]) @ Dwz.T
        return q.reshape(*lead, *self.shape_p)

    def divergence_T(self, p: np.ndarray) -> np.ndarray:
        """D^T p: the weak pressure gradient, ``(p, div v)`` for every velocity basis v; ``p``
        of shape (np2, npz) or a stack (..., np2, npz)."""
        lead = p.shape[:-2]
        if self.tensor is not None:
            q = self.to_kron(p).reshape(-1, *self._pk)
            g = namespace(q).stack([k(q) for k in self._grad_k], axis=1)
            return g.reshape(*lead, 3, *self.shape_u)
        P = p.reshape(-1, *self.shape_p)
        (Dx, Dy, J2), (Jz, Dwz), left = self._div2, self._divz, self._left
        pJ = P @ Jz
        g = namespace(P).stack([left(Dx.T, pJ), left(Dy.T, pJ), left(J2.T, P @ Dwz)], axis=1)
        return g.reshape(*lead, 3, *self.shape_u)

    def pressure_operator(self, p: np.ndarray) -> np.ndarray:
        """E p with E = D B^-1 D^T = E2 (x) Mz + M2 (x) Ez (the PN-PN-2 pressure operator)."""
        o2, oz = self.o2, self.oz
        return o2.Ep @ p @ oz.Mp.T + o2.Mp @ p @ oz.Ep.T

    def pressure_divergence(self, u: np.ndarray) -> np.ndarray:
        """The divergence of u at the pressure (Gauss) points: (Gauss mass)^-1 D u."""
        return self.divergence(u) / self.mass_p

    # -- local (element) representation ----------------------------------------------------
    def to_local(self, f: np.ndarray) -> np.ndarray:
        """Free-node field(s) ``(..., n2, nz)`` -> element nodes ``(..., E2, N+1, N+1, Kz, N+1)``
        (zero on walls)."""
        m2, mz, n1 = self.mesh.mesh2d, self.mesh.meshz, self.N + 1
        lead = f.shape[:-2]
        n2, nz = self.shape_u
        g = np.ascontiguousarray(f.reshape(-1, n2, nz) @ self.QzT)  # (m, n2, nlz)
        out = gather_rows(g, self._l2f2)  # (m, nl2, nlz)
        return out.reshape(*lead, m2.E, n1, n1, mz.K, n1)

    def assemble(self, f_local: np.ndarray, weighted: bool = True) -> np.ndarray:
        """Integrate element-node values against the velocity basis: ``sum B_local f`` scattered
        to the free nodes (``weighted=False``: plain scatter-add). Accepts ``(..., E2, N+1, N+1,
        Kz, N+1)``."""
        lead = f_local.shape[:-5]
        g = f_local * self.mass_local if weighted else f_local
        g = np.ascontiguousarray(g.reshape(-1, self._l2f2.size, self._nlz))
        out = scatter_add_rows(g, self._l2f2, self.shape_u[0]) @ self.Qz  # (m, n2, nz)
        return out.reshape(*lead, *self.shape_u)

    def gradient_local(self, f_local: np.ndarray) -> np.ndarray:
        """Gradient of element-node field(s) ``(..., E2, n1, n1, Kz, n1)`` -> ``(..., 3, ...)``
        at the GLL points."""
        D = self.o2.D
        n1 = self.N + 1
        sh = f_local.shape
        f = f_local.reshape(-1, n1, n1 * self._nlz)
        fr = (D @ f).reshape(sh)  # d/dr
        fs = (D @ f.reshape(-1, n1, self._nlz)).reshape(sh)  # d/ds
        dx = self._gxr * fr + self._gxs * fs
        dy = self._gyr * fr + self._gys * fs
        return np.stack([dx, dy, self._dz(f_local)], axis=-6)

    def _dz(self, f_local: np.ndarray) -> np.ndarray:
        return (f_local @ self._Dz_T) * self._dtdz

    def convective_load(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray | float]:
        """The assembled -(u . grad) u of u (3, n2, nz) or a stack (B, 3, n2, nz), and the
        largest reference-space speed |u.grad r| + |u.grad s| + |u.grad t| (per field of a
        stack) for the CFL number: the fused numba kernel (``kernels.convective_load``), or
        its torch form on the torch copy of these operators (``_convective_load_torch``)."""
        U = np.ascontiguousarray(u.reshape(-1, 3, *self.shape_u))
        m = self._metric_c
        out, smax = convective_load(U, self._l2f2, self._lz2f, self.o2.D, *m, self._dtdz_c,
                                    self._mass_local_c)
        if u.ndim == 3:
            return out[0], float(smax[0])
        return out.reshape(u.shape), smax

    def _convective_load_torch(self, u):
        """``convective_load`` of the torch copy (``kernels_torch.convective_load``)."""
        from .kernels_torch import convective_load as convective_load_torch

        out, smax = convective_load_torch(self, u.reshape(-1, 3, *self.shape_u))
        return (out[0], smax[0]) if u.ndim == 3 else (out.reshape(u.shape), smax)

    def advection_local(self, ul: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u . grad) u at the element GLL points for local velocity ``ul`` (3, E2, n1, n1, Kz,
        n1), and the reference-space speed |u.grad r| + |u.grad s| + |u.grad t| (for the CFL);
        the numpy reference of the kernel in ``convective_load``."""
        D = self.o2.D
        n1 = self.N + 1
        sh = ul.shape
        Ur = ul[0] * self._gxr + ul[1] * self._gyr  # u . grad r
        Us = ul[0] * self._gxs + ul[1] * self._gys
        f = ul.reshape(-1, n1, n1 * self._nlz)
        fr = (D @ f).reshape(sh)
        fs = (D @ f.reshape(-1, n1, self._nlz)).reshape(sh)
        Ut = ul[2] * self._dtdz
        adv = Ur * fr + Us * fs + ul[2] * self._dz(ul)
        return adv, np.abs(Ur) + np.abs(Us) + np.abs(Ut)

    def velocity_gradient(self, u: np.ndarray) -> np.ndarray:
        """``grad_u[i, j] = d u_i / d x_j`` at every element GLL point (1/s)."""
        return self.gradient_local(self.to_local(u))

    def vorticity(self, u: np.ndarray) -> np.ndarray:
        """curl u at the element GLL points, shape ``(3, E2, n1, n1, Kz, n1)`` (1/s)."""
        g = self.velocity_gradient(u)
        return np.stack([g[2, 1] - g[1, 2], g[0, 2] - g[2, 0], g[1, 0] - g[0, 1]])

    def strain_rate(self, u: np.ndarray) -> np.ndarray:
        """e_ij = (du_i/dx_j + du_j/dx_i)/2 at the element GLL points (1/s)."""
        g = self.velocity_gradient(u)
        return 0.5 * (g + np.swapaxes(g, 0, 1))

    def coordinates_local(self) -> np.ndarray:
        """(3, E2, n1, n1, Kz, n1) coordinates of the element GLL points (micrometres)."""
        m2, mz = self.mesh.mesh2d, self.mesh.meshz
        sh = (m2.E, self.N + 1, self.N + 1, mz.K, self.N + 1)
        x = np.broadcast_to(m2.x[:, :, :, None, None], sh)
        y = np.broadcast_to(m2.y[:, :, :, None, None], sh)
        z = np.broadcast_to(mz.x_local[None, None, None], sh)
        return np.stack([x, y, z])

    def free_coordinates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coordinates (x1, x2, x3) of the free velocity nodes, each broadcast to (n2, nz)."""
        m2, mz = self.mesh.mesh2d, self.mesh.meshz
        sh = self.shape_u
        return (np.broadcast_to(m2.x_free[:, None], sh), np.broadcast_to(m2.y_free[:, None], sh),
                np.broadcast_to(mz.x_free[None, :], sh))

    def interpolate_free(self, func) -> np.ndarray:
        """Evaluate ``func(x1, x2, x3)`` (scalar or stacked components) at the free nodes."""
        return np.asarray(func(*self.free_coordinates()), dtype=float)

    def pressure_points(self) -> np.ndarray:
        """(3, np2, npz) coordinates of the pressure (Gauss) points."""
        m2, mz = self.mesh.mesh2d, self.mesh.meshz
        b = element_basis(self.N)
        Ig = b["Ig"]
        xg = np.einsum("ia,jb,eab->eij", Ig, Ig, m2.x).reshape(-1)
        yg = np.einsum("ia,jb,eab->eij", Ig, Ig, m2.y).reshape(-1)
        zg = (mz.breakpoints[:-1, None] + (b["zg"][None] + 1) * mz.jac[:, None]).ravel()
        sh = (xg.size, zg.size)
        return np.stack([np.broadcast_to(xg[:, None], sh), np.broadcast_to(yg[:, None], sh),
                         np.broadcast_to(zg[None, :], sh)])

    def evaluate(self, f: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Values of free-node field(s) ``(..., n2, nz)`` at arbitrary points (n, 3) by the
        elements' own polynomials (column-structured x1-x2 meshes)."""
        m2, mz = self.mesh.mesh2d, self.mesh.meshz
        if m2.columns is None:
            raise ValueError("evaluate needs a column-structured x1-x2 mesh")
        z = element_basis(self.N)["z"]
        N = self.N
        fl = self.to_local(f)  # (..., E2, a, b, K, c)
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        out = np.empty(f.shape[:-2] + (pts.shape[0],))
        bx = m2.columns
        for i, (x, y, w) in enumerate(pts):
            if m2.periodic[0]:
                x = bx[0] + (x - bx[0]) % (bx[-1] - bx[0])
            if mz.periodic:
                w = mz.breakpoints[0] + (w - mz.breakpoints[0]) % mz.length
            col = int(np.clip(np.searchsorted(bx, x, side="right") - 1, 0, bx.size - 2))
            r = _invert_1d(z, m2.X[col * N:(col + 1) * N + 1, 0], x)
            lr = interpolation_matrix(z, [r])[0]
            els = np.nonzero(m2.elem_col == col)[0]
            found = None
            for e in els:
                ys = lr @ m2.y[e]  # x2 along the line r = const in element e
                if ys[0] - 1e-12 <= y <= ys[-1] + 1e-12:
                    found = (e, _invert_1d(z, ys, y))
                    break
            k = int(np.clip(np.searchsorted(mz.breakpoints, w, side="right") - 1, 0, mz.K - 1))
            if found is None or not (mz.breakpoints[0] - 1e-12 <= w <= mz.breakpoints[-1] + 1e-12):
                raise ValueError(f"point {pts[i]} is outside the mesh")
            e, s = found
            t = 2 * (w - mz.breakpoints[k]) / (mz.breakpoints[k + 1] - mz.breakpoints[k]) - 1
            ls = interpolation_matrix(z, [s])[0]
            lt = interpolation_matrix(z, [t])[0]
            out[..., i] = np.einsum("...abc,a,b,c->...", fl[..., e, :, :, k, :], lr, ls, lt)
        return out

    # -- fluxes ----------------------------------------------------------------------------
    def flux_volume(self, u: np.ndarray) -> float:
        """Q = (1/L1) * integral of u1 over the domain (um^3/s)."""
        return float(np.sum(self.B * u[0]) / self.mesh.L1)

    def flux_section(self, u: np.ndarray, x1: float) -> float:
        """Q through the cross-section x1 = const (um^3/s), integrated exactly for the discrete
        field (x1 = const is a reference line r = r_c in every element of one column)."""
        m2, _mz = self.mesh.mesh2d, self.mesh.meshz
        if m2.columns is None:
            raise ValueError("flux_section needs a column-structured x1-x2 mesh")
        bx = m2.columns
        L = bx[-1] - bx[0]
        c = bx[0] + (x1 - bx[0]) % L if m2.periodic[0] else float(x1)
        if not (bx[0] <= c <= bx[-1]):
            raise ValueError(f"x1={x1}: cross-section must lie in [{bx[0]}, {bx[-1]}]")
        col = int(min(np.searchsorted(bx, c, side="right") - 1, bx.size - 2))
        b = element_basis(self.N)
        z, w = b["z"], b["w"]
        xn = m2.X[col * self.N:(col + 1) * self.N + 1, 0]
        r = _invert_1d(z, xn, c)
        lr = interpolation_matrix(z, [r])[0]
        els = np.nonzero(m2.elem_col == col)[0]
        ul = self.to_local(u[0])[els]  # (ne, a, b, K, c)
        line = np.einsum("a,eabkc->ebkc", lr, ul)
        ys = np.einsum("a,eab->eb", lr, m2.ys[els])
        wz = self.oz.mass_local  # (K, c)
        return float(np.einsum("ebkc,eb,b,kc->", line, ys, w, wz))


def _invert_1d(z: np.ndarray, xn: np.ndarray, c: float) -> float:
    """Solve x(r) = c for the Lagrange interpolant through (z, xn), r in [-1, 1]."""
    D = derivative_matrix(z)
    dx = D @ xn
    r = -1.0 + 2.0 * (c - xn[0]) / (xn[-1] - xn[0])
    for _ in range(50):
        l = interpolation_matrix(z, [r])[0]
        f = l @ xn - c
        step = f / (l @ dx)
        r = float(np.clip(r - step, -1.0, 1.0))
        if abs(step) < 1e-15:
            break
    return r
