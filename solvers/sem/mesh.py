"""Spectral-element meshes: a 1D element line (x3), a structured quadrilateral mesh of the
x1-x2 plane (straight or curved, isoparametric), and their extrusion into hexahedra.

Every 3D mesh of the project is an extrusion along x3: ``ExtrudedMesh = Mesh2D x Mesh1D``. The
operators exploit this (``solvers.sem.fast_diag``). Velocity nodes are the GLL points of order
``N``; no-slip walls are eliminated (homogeneous Dirichlet), periodic directions identify end
nodes. Lengths are in micrometres.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .memory import check_memory
from .quadrature import check_order, element_basis

__all__ = ["ExtrudedMesh", "Mesh1D", "Mesh2D", "box_mesh", "graded_breakpoints",
           "is_tensor_product", "structured_mesh2d"]


def _check_breakpoints(name: str, b: Sequence[float]) -> np.ndarray:
    b = np.asarray(b, dtype=float)
    if b.ndim != 1 or b.size < 2:
        raise ValueError(f"{name}: need at least 2 breakpoints (1 element), got {b.size}")
    if not np.all(np.isfinite(b)):
        raise ValueError(f"{name}: breakpoints must be finite")
    h = np.diff(b)
    if np.any(h <= 0):
        k = int(np.argmax(h <= 0))
        raise ValueError(
            f"{name}: element {k} has length {h[k]:.3g}; element lengths must be > 0 "
            "(breakpoints strictly increasing)"
        )
    return b


def graded_breakpoints(x0: float, x1: float, n: int, ratio: float = 1.0,
                       toward: str = "both") -> np.ndarray:
    """Breakpoints of ``n`` elements on ``[x0, x1]``, each element toward the graded end(s)
    ``ratio`` times its neighbour (``ratio = 1``: uniform; ``ratio = 0.25``: strong geometric
    refinement toward walls, which restores fast convergence at corner singularities).

    ``toward``: ``"both"`` (symmetric, both ends), ``"low"``, ``"high"``.
    """
    if not (x1 > x0):
        raise ValueError(f"length x1 - x0 = {x1 - x0:.3g}: must be > 0")
    if int(n) != n or n < 1:
        raise ValueError(f"n={n!r}: number of elements must be an integer >= 1")
    if not (0.0 < ratio <= 1.0):
        raise ValueError(f"ratio={ratio!r}: grading ratio must be in (0, 1]")
    n = int(n)
    if toward == "both":
        d = np.abs(np.arange(n) - (n - 1) / 2.0) - (0.5 if n % 2 == 0 else 0.0)
        sizes = ratio**d
    elif toward == "low":
        sizes = ratio ** np.arange(n)[::-1].astype(float)
    elif toward == "high":
        sizes = ratio ** np.arange(n).astype(float)
    else:
        raise ValueError(f"toward={toward!r}: must be 'both', 'low' or 'high'")
    b = np.concatenate([[0.0], np.cumsum(sizes)])
    return x0 + (x1 - x0) * b / b[-1]


@dataclass
class Mesh1D:
    """A line of elements with GLL nodes of order ``N``; ``periodic`` or walls at both ends."""

    breakpoints: np.ndarray
    N: int
    periodic: bool = False

    def __post_init__(self) -> None:
        self.N = check_order(self.N)
        self.breakpoints = _check_breakpoints("x3 breakpoints", self.breakpoints)
        K, N = self.K, self.N
        z = element_basis(N)["z"]
        h = np.diff(self.breakpoints)
        self.jac = h / 2.0  # dx/dt per element
        self.x_local = self.breakpoints[:-1, None] + (z[None, :] + 1.0) * self.jac[:, None]
        n_full = K * N + 1
        idx = np.arange(K)[:, None] * N + np.arange(N + 1)[None, :]
        if self.periodic:
            self.n_global = K * N
            self.l2g = idx % self.n_global
            free_global = np.arange(self.n_global)
        else:
            self.n_global = n_full
            self.l2g = idx
            free_global = np.arange(1, n_full - 1)
        gmap = -np.ones(self.n_global, dtype=np.int64)
        gmap[free_global] = np.arange(free_global.size)
        self.l2f = gmap[self.l2g]  # local node -> free index, -1 on walls
        self.n_free = int(free_global.size)
        if self.n_free == 0:
            raise ValueError("x3 mesh: no free nodes (N and element count too small for walls)")
        x_glob = np.empty(self.n_global)
        x_glob[self.l2g.ravel()] = self.x_local.ravel()
        self.x_free = x_glob[free_global]

    @property
    def K(self) -> int:
        return self.breakpoints.size - 1

    @property
    def length(self) -> float:
        return float(self.breakpoints[-1] - self.breakpoints[0])


class Mesh2D:
    """Structured quadrilateral spectral-element mesh of the x1-x2 plane.

    The mesh is a grid of ``Kx x Ky`` elements given by the unwrapped GLL node coordinates
    ``X, Y`` of shape ``(Kx*N + 1, Ky*N + 1)``; element geometry is isoparametric (the node
    positions interpolated by degree-``N`` polynomials), so curved walls are represented to
    spectral accuracy. ``periodic = (px1, px2)`` identifies the end nodes of each direction.

    ``columns``: x1 breakpoints when every element column has straight vertical sides and x1
    linear in the first reference coordinate (box and lobed meshes); cross-section fluxes use it.
    """

    def __init__(self, X: np.ndarray, Y: np.ndarray, N: int,
                 periodic: tuple[bool, bool] = (True, False),
                 columns: np.ndarray | None = None) -> None:
        N = check_order(N)
        X = np.asarray(X, dtype=float)
        Y = np.asarray(Y, dtype=float)
        if X.shape != Y.shape or X.ndim != 2:
            raise ValueError("X and Y must be 2D arrays of the same shape")
        nI, nJ = X.shape
        if (nI - 1) % N or (nJ - 1) % N or nI < N + 1 or nJ < N + 1:
            raise ValueError(f"node grid {X.shape} is not (Kx*N + 1, Ky*N + 1) for N={N}")
        self.N = N
        self.Kx, self.Ky = (nI - 1) // N, (nJ - 1) // N
        self.periodic = (bool(periodic[0]), bool(periodic[1]))
        self.X, self.Y = X, Y
        self.columns = None if columns is None else np.asarray(columns, dtype=float)
        Kx, Ky = self.Kx, self.Ky
        a = np.arange(N + 1)
        # element e = ex * Ky + ey; local node (a, b): a along r (x1-like), b along s
        ex, ey = np.divmod(np.arange(Kx * Ky), Ky)
        I = ex[:, None, None] * N + a[None, :, None]
        J = ey[:, None, None] * N + a[None, None, :]
        self.elem_col = ex
        self.elem_row = ey
        self.x = X[I, J]
        self.y = Y[I, J]
        nIg = Kx * N if self.periodic[0] else Kx * N + 1
        nJg = Ky * N if self.periodic[1] else Ky * N + 1
        self.n_global = nIg * nJg
        Ig, Jg = I % nIg, J % nJg
        self.l2g = Ig * nJg + Jg  # (E, N+1, N+1)
        wall = np.zeros((nIg, nJg), dtype=bool)
        if not self.periodic[0]:
            wall[0, :] = wall[-1, :] = True
        if not self.periodic[1]:
            wall[:, 0] = wall[:, -1] = True
        wall = wall.ravel()
        gmap = -np.ones(self.n_global, dtype=np.int64)
        gmap[~wall] = np.arange(int((~wall).sum()))
        self.n_free = int((~wall).sum())
        if self.n_free == 0:
            raise ValueError("x1-x2 mesh: no free nodes")
        self.l2f = gmap[self.l2g]
        free = self.l2f >= 0
        self.x_free = np.empty(self.n_free)
        self.y_free = np.empty(self.n_free)
        self.x_free[self.l2f[free]] = self.x[free]
        self.y_free[self.l2f[free]] = self.y[free]
        self._geometry()

    @property
    def E(self) -> int:
        return self.Kx * self.Ky

    def _geometry(self) -> None:
        basis = element_basis(self.N)
        D, Ig, w, wg = basis["D"], basis["Ig"], basis["w"], basis["wg"]
        x, y = self.x, self.y
        self.xr = np.einsum("ia,eab->eib", D, x)
        self.xs = np.einsum("jb,eab->eaj", D, x)
        self.yr = np.einsum("ia,eab->eib", D, y)
        self.ys = np.einsum("jb,eab->eaj", D, y)
        self.jac = self.xr * self.ys - self.xs * self.yr
        # the same metric terms at the Gauss (pressure) points, exact for the polynomial map
        g = lambda f: np.einsum("ia,jb,eab->eij", Ig, Ig, f)  # noqa: E731
        self.xr_g, self.xs_g, self.yr_g, self.ys_g = g(self.xr), g(self.xs), g(self.yr), g(self.ys)
        self.jac_g = self.xr_g * self.ys_g - self.xs_g * self.yr_g
        for name, jac in (("GLL", self.jac), ("Gauss", self.jac_g)):
            bad = np.nonzero(jac.reshape(self.E, -1).min(axis=1) <= 0)[0]
            if bad.size:
                e = int(bad[0])
                raise ValueError(
                    f"element {e} (column {self.elem_col[e]}, row {self.elem_row[e]}) is inverted "
                    f"or tangled: Jacobian min {jac[e].min():.3g} at its {name} points; the "
                    "Jacobian must be > 0 at every quadrature point"
                )
        self.mass = w[None, :, None] * w[None, None, :] * self.jac  # GLL weights x J
        self.mass_g = wg[None, :, None] * wg[None, None, :] * self.jac_g

    @property
    def area(self) -> float:
        """Area of the x1-x2 section by GLL quadrature of the isoparametric map."""
        return float(self.mass.sum())

    def min_spacing(self) -> np.ndarray:
        """Per-element smallest distance between neighbouring GLL nodes (for the CFL number)."""
        dx_r = np.hypot(np.diff(self.x, axis=1), np.diff(self.y, axis=1))
        dx_s = np.hypot(np.diff(self.x, axis=2), np.diff(self.y, axis=2))
        return np.minimum(dx_r.reshape(self.E, -1).min(1), dx_s.reshape(self.E, -1).min(1))


def is_tensor_product(m2: Mesh2D) -> bool:
    """True when the x1-x2 mesh is a tensor product of 1D meshes (straight element columns and
    rows: x1 constant along every node column, x2 along every node row, as in a box), the
    meshes whose every solver is a full fast diagonalisation."""
    return bool(np.allclose(m2.X, m2.X[:, :1], rtol=0, atol=1e-13)
                and np.allclose(m2.Y, m2.Y[:1, :], rtol=0, atol=1e-13))


def structured_mesh2d(bx: np.ndarray, eta: np.ndarray, N: int,
                      y_lo: Callable[[np.ndarray], np.ndarray],
                      y_hi: Callable[[np.ndarray], np.ndarray],
                      periodic: tuple[bool, bool] = (True, False),
                      x1_nodes: np.ndarray | None = None) -> Mesh2D:
    """Column x layer mesh: columns between x1 breakpoints ``bx``, layers at fractions ``eta``
    (0..1) of the local height between the lower and upper walls ``y_lo(x1)``, ``y_hi(x1)``.

    ``x1_nodes`` (optional, ``Kx*N + 1`` values) places the GLL node columns; by default they are
    affine in each column. A curved wall is best sampled at nodes uniform in its own parameter
    (the arc angle), which keeps the isoparametric map analytic."""
    bx = _check_breakpoints("x1 breakpoints", bx)
    eta = _check_breakpoints("x2 layer fractions", eta)
    N = check_order(N)
    z = element_basis(int(N))["z"]
    x1 = np.concatenate([bx[:-1, None] + (z[None, :-1] + 1) / 2 * np.diff(bx)[:, None]]
                        ).ravel()
    x1 = np.append(x1, bx[-1])
    if x1_nodes is not None:
        x1_nodes = np.asarray(x1_nodes, dtype=float)
        if x1_nodes.shape != x1.shape or np.any(np.diff(x1_nodes) <= 0):
            raise ValueError(f"x1_nodes: need {x1.size} strictly increasing values")
        if not np.allclose(x1_nodes[::int(N)], bx, rtol=0, atol=1e-12):
            raise ValueError("x1_nodes: every N-th node must sit on a column breakpoint")
        x1 = x1_nodes
    s = np.concatenate([eta[:-1, None] + (z[None, :-1] + 1) / 2 * np.diff(eta)[:, None]]).ravel()
    s = (np.append(s, eta[-1]) - eta[0]) / (eta[-1] - eta[0])
    lo, hi = np.asarray(y_lo(x1), float), np.asarray(y_hi(x1), float)
    X = np.repeat(x1[:, None], s.size, axis=1)
    Y = lo[:, None] + s[None, :] * (hi - lo)[:, None]
    return Mesh2D(X, Y, int(N), periodic=periodic, columns=bx)


@dataclass
class ExtrudedMesh:
    """Hexahedral mesh ``mesh2d x meshz``: the x1-x2 mesh extruded along x3."""

    mesh2d: Mesh2D
    meshz: Mesh1D
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mesh2d.N != self.meshz.N:
            raise ValueError(f"N mismatch: x1-x2 mesh has N={self.mesh2d.N}, x3 mesh "
                             f"N={self.meshz.N}")
        # the 3D arrays (operators, fields) come later: refuse a mesh they would not fit
        m2 = self.mesh2d
        check_memory((m2.Kx, m2.Ky, self.meshz.K), self.N, curved=not is_tensor_product(m2))

    @property
    def N(self) -> int:
        return self.mesh2d.N

    @property
    def n_elements(self) -> int:
        return self.mesh2d.E * self.meshz.K

    @property
    def n_velocity(self) -> int:
        """Free velocity unknowns per component."""
        return self.mesh2d.n_free * self.meshz.n_free

    @property
    def n_pressure(self) -> int:
        return self.n_elements * (self.N - 1) ** 3

    @property
    def volume(self) -> float:
        return self.mesh2d.area * self.meshz.length

    @property
    def periodic(self) -> tuple[bool, bool, bool]:
        return (*self.mesh2d.periodic, self.meshz.periodic)

    @property
    def L1(self) -> float:
        m = self.mesh2d
        if m.columns is None:
            return float(m.X.max() - m.X.min())
        return float(m.columns[-1] - m.columns[0])


def box_mesh(lengths: Sequence[float] = (24.0, 6.0, 4.0),
             elements: Sequence[int] = (12, 3, 2), N: int = 4,
             periodic: Sequence[bool] = (True, False, False),
             ratio: Sequence[float] = (1.0, 1.0, 1.0),
             origin: Sequence[float] | None = None,
             breakpoints: Sequence[Sequence[float] | None] | None = None) -> ExtrudedMesh:
    """Box ``L1 x L2 x L3`` with ``K1 x K2 x K3`` elements of order ``N``.

    ``periodic`` per direction (otherwise no-slip walls at both ends); ``ratio`` grades the
    element sizes geometrically toward the walls (see ``graded_breakpoints``); explicit
    ``breakpoints`` per direction override both. ``origin`` defaults to ``(0, -L2/2, -L3/2)``.
    """
    lengths = [float(v) for v in lengths]
    for i, L in enumerate(lengths):
        if not (np.isfinite(L) and L > 0):
            raise ValueError(f"lengths[{i}]={L!r}: box lengths must be > 0")
    N = check_order(N)
    for i, K in enumerate(elements):
        if int(K) != K or K < 1:
            raise ValueError(f"elements[{i}]={K!r}: element counts must be integers >= 1")
    if len(elements) == 3:  # before anything of the mesh's size is allocated
        bp = [None] * 3 if breakpoints is None else list(breakpoints)
        check_memory(tuple(int(elements[d]) if bp[d] is None else max(len(bp[d]) - 1, 1)
                           for d in range(3)), N)
    if origin is None:
        origin = (0.0, -lengths[1] / 2, -lengths[2] / 2)
    bps = []
    for d in range(3):
        given = None if breakpoints is None else breakpoints[d]
        if given is not None:
            bps.append(_check_breakpoints(f"x{d + 1} breakpoints", given))
        else:
            r = 1.0 if periodic[d] else ratio[d]
            bps.append(graded_breakpoints(origin[d], origin[d] + lengths[d], int(elements[d]), r))
    b2 = bps[1]
    eta = (b2 - b2[0]) / (b2[-1] - b2[0])
    m2 = structured_mesh2d(bps[0], eta, N, lambda x: np.full_like(x, b2[0]),
                           lambda x: np.full_like(x, b2[-1]),
                           periodic=(bool(periodic[0]), bool(periodic[1])))
    mz = Mesh1D(bps[2], N, periodic=bool(periodic[2]))
    return ExtrudedMesh(m2, mz, info={"kind": "box", "lengths": lengths})
