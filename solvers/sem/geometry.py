"""The lobed channel of the gear pump: a channel ``L1 x W2 x W3`` (periodic in x1) united with
cylindrical cavities of axis x3 that bulge out of its side walls, meshed with curved
isoparametric elements (columns with straight x1 = const sides, walls following the arcs).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .memory import check_memory
from .mesh import ExtrudedMesh, Mesh1D, graded_breakpoints, structured_mesh2d
from .quadrature import check_order, element_basis

__all__ = ["Cavity", "is_lobed", "lobed_area", "lobed_mesh", "plane_walls", "wall_distance"]


@dataclass(frozen=True)
class Cavity:
    """A cylinder of radius ``R`` centred at ``(xc, yc)`` in the x1-x2 plane (axis x3)."""

    xc: float
    yc: float
    R: float


def _cavity_list(cavities: Sequence, W2: float, L1: float, x0: float) -> list[tuple[Cavity, int]]:
    out = []
    for k, c in enumerate(cavities):
        c = c if isinstance(c, Cavity) else Cavity(*map(float, c))
        if not (c.R > 0):
            raise ValueError(f"cavities[{k}]: R={c.R!r} must be > 0")
        # the wall the cylinder crosses: +1 upper (x2 = W2/2), -1 lower (x2 = -W2/2)
        side = 1 if c.yc >= 0 else -1
        d = side * (W2 / 2) - c.yc  # signed distance centre -> wall along +side
        if not (abs(d) < c.R):
            raise ValueError(f"cavities[{k}]: the circle (yc={c.yc}, R={c.R}) does not cross "
                             f"the wall x2={side * W2 / 2}; need |W2/2 - |yc|| < R")
        if side * c.yc - c.R <= -W2 / 2:
            raise ValueError(f"cavities[{k}]: the circle reaches the opposite wall; need "
                             f"R - |yc| < W2/2")
        s = np.sqrt(c.R**2 - d**2)
        if not (x0 < c.xc - s and c.xc + s < x0 + L1):
            raise ValueError(f"cavities[{k}]: the lobe [{c.xc - s:.3f}, {c.xc + s:.3f}] must lie "
                             f"inside ({x0}, {x0 + L1})")
        out.append((c, side))
    for side in (1, -1):
        iv = sorted((c.xc - _half(c, side, W2), c.xc + _half(c, side, W2))
                    for c, s in out if s == side)
        for (_a0, a1), (b0, _b1) in zip(iv, iv[1:]):
            if b0 < a1:
                raise ValueError("cavities: two lobes on the same wall overlap in x1")
    return out


def _half(c: Cavity, side: int, W2: float) -> float:
    d = W2 / 2 - side * c.yc
    return float(np.sqrt(c.R**2 - d**2))


def lobed_area(L1: float, W2: float, cavities: Sequence, x0: float = 0.0) -> float:
    """Exact x1-x2 area of the channel united with its lobes (circular segments beyond the
    walls), in square micrometres."""
    return _area(L1, W2, _cavity_list(cavities, W2, L1, x0))


def _area(L1: float, W2: float, cav: list[tuple[Cavity, int]]) -> float:
    area = L1 * W2
    for c, side in cav:
        d = W2 / 2 - side * c.yc
        area += c.R**2 * np.arccos(d / c.R) - d * np.sqrt(c.R**2 - d**2)
    return float(area)


def lobed_mesh(L1: float = 19.0, W2: float = 6.0, W3: float = 4.0,
               cavities: Sequence = ((9.5, 2.25, 3.5), (9.5, -2.25, 3.5)),
               N: int = 6, h1: float = 2.0, lobe_columns: int = 4, layers: int = 4,
               layers_x3: int = 2, ratio_x3: float = 1.0, x0: float = 0.0) -> ExtrudedMesh:
    """Mesh of the gear-pump channel: ``L1 x W2 x W3`` (x1 periodic from ``x0``, walls at
    ``x2 = +-W2/2`` and ``x3 = +-W3/2``) united with cylindrical ``cavities`` ``(xc, yc, R)``.

    ``h1``: target column width outside the lobes; ``lobe_columns``: columns across each lobe;
    ``layers``: elements across x2; ``layers_x3``, ``ratio_x3``: elements and grading in x3.
    """
    for name, v in (("L1", L1), ("W2", W2), ("W3", W3), ("h1", h1)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}={v!r}: must be > 0")
    for name, v in (("lobe_columns", lobe_columns), ("layers", layers), ("layers_x3", layers_x3)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name}={v!r}: must be an integer >= 1")
    N = check_order(N)
    cav = _cavity_list(cavities, W2, L1, x0)
    arcs = [(c.xc - _half(c, side, W2), c.xc + _half(c, side, W2), c) for c, side in cav]
    # before anything of the mesh's size is allocated: a lower bound of the column count (the
    # channel outside the lobes in columns of at most h1, and one lobe's columns), then the
    # exact count
    lower = "raise h1, or lower lobe_columns, layers, layers_x3 or the polynomial order N"
    least = max(1, int((L1 - sum(hi - lo for lo, hi, _ in arcs)) / h1)) + (
        int(lobe_columns) if arcs else 0)
    check_memory((least, int(layers), int(layers_x3)), N, curved=True, lower=lower,
                 what=f"lobed mesh of at least {least} x {int(layers)} x {int(layers_x3)} "
                      f"elements (h1={h1:g}), N={N}")
    bx = _column_breakpoints(cav, arcs, W2, L1, x0, h1, int(lobe_columns))
    check_memory((bx.size - 1, int(layers), int(layers_x3)), N, curved=True, lower=lower,
                 what=f"lobed mesh {bx.size - 1} x {int(layers)} x {int(layers_x3)} elements, "
                      f"N={N}")
    x1n = _column_nodes(bx, arcs, N)
    eta = np.linspace(0.0, 1.0, int(layers) + 1)
    m2 = structured_mesh2d(bx, eta, N, lambda x: _wall(x, -1, W2, cav),
                           lambda x: _wall(x, 1, W2, cav), periodic=(True, False), x1_nodes=x1n)
    bz = graded_breakpoints(-W3 / 2, W3 / 2, int(layers_x3), ratio_x3)
    mz = Mesh1D(bz, N, periodic=False)
    info = {"kind": "lobed", "L1": L1, "W2": W2, "W3": W3,
            "cavities": [(c.xc, c.yc, c.R) for c, _ in cav],
            "exact_area": _area(L1, W2, cav)}
    return ExtrudedMesh(m2, mz, info=info)


def _column_breakpoints(cav: list, arcs: list, W2: float, L1: float, x0: float, h1: float,
                        lobe_columns: int) -> np.ndarray:
    """x1 breakpoints: the lobe ends (wall kinks) plus ``lobe_columns`` columns across each
    lobe, uniform in the arc angle; columns of width about ``h1`` elsewhere."""
    fixed = [x0, x0 + L1]
    for c, side in cav:
        th = np.arcsin(_half(c, side, W2) / c.R)
        fixed += list(c.xc + c.R * np.sin(np.linspace(-th, th, lobe_columns + 1)))
    fixed = np.unique(np.round(np.array(fixed), 12))
    mid = 0.5 * (fixed[:-1] + fixed[1:])
    bx = [fixed[0]]
    for k in range(fixed.size - 1):
        a, b = fixed[k], fixed[k + 1]
        inside = any(lo < mid[k] < hi for lo, hi, _ in arcs)
        n = 1 if inside else max(1, int(np.ceil((b - a) / h1 - 1e-9)))
        bx += list(np.linspace(a, b, n + 1)[1:])
    return np.array(bx)


def _column_nodes(bx: np.ndarray, arcs: list, N: int) -> np.ndarray:
    """x1 of the GLL node columns: affine in straight columns, uniform in the arc angle inside
    a lobe column (x1 = xc + R sin theta), which keeps the isoparametric map analytic."""
    zgll = element_basis(N)["z"]
    t = (zgll[1:] + 1) / 2
    x1n = [bx[:1]]
    for a, b in zip(bx[:-1], bx[1:]):
        arc = [c for lo, hi, c in arcs if lo < 0.5 * (a + b) < hi]
        if arc:
            c = arc[0]
            ta, tb = np.arcsin((a - c.xc) / c.R), np.arcsin((b - c.xc) / c.R)
            xs = c.xc + c.R * np.sin(ta + t * (tb - ta))
            xs[-1] = b
        else:
            xs = a + t * (b - a)
        x1n.append(xs)
    return np.concatenate(x1n)


def _wall(x: np.ndarray, side: int, W2: float, cav: list) -> np.ndarray:
    """x2 of the lower (side -1) or upper (+1) wall at x1 = x, lobes included."""
    y = np.full_like(np.asarray(x, float), side * W2 / 2)
    for c, s in cav:
        if s == side:
            r2 = c.R**2 - (x - c.xc) ** 2
            bulge = c.yc + side * np.sqrt(np.maximum(r2, 0.0))
            y = np.where(side * bulge > side * y, bulge, y)
    return y


def plane_walls(mesh: ExtrudedMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plane walls of a mesh as (axis, position, inward sign) arrays, one entry a wall."""
    m2, mz = mesh.mesh2d, mesh.meshz
    axes, pos, sign = [], [], []
    bounds = [(m2.X.min(), m2.X.max(), m2.periodic[0]),
              (m2.Y.min(), m2.Y.max(), m2.periodic[1]),
              (mz.breakpoints[0], mz.breakpoints[-1], mz.periodic)]
    lobed = is_lobed(mesh)
    for i, (lo, hi, per) in enumerate(bounds):
        if per or (lobed and i == 1):  # the lobed channel's x2 walls are curved
            continue
        axes += [i, i]
        pos += [float(lo), float(hi)]
        sign += [1.0, -1.0]
    return np.array(axes, dtype=np.int64), np.array(pos), np.array(sign)


def is_lobed(mesh: ExtrudedMesh) -> bool:
    """True for a lobed channel (curved x2 walls), False for a box."""
    return mesh.info.get("kind") == "lobed"


def wall_distance(mesh: ExtrudedMesh, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (um) from points Y (n, 3) to the nearest wall of ``mesh`` and the unit normal
    pointing into the fluid; negative distance: outside the fluid. Periodic directions have no
    walls. Box meshes and lobed channels (rectangle united with discs, extruded) are known."""
    Y = np.atleast_2d(np.asarray(Y, dtype=float))
    n = Y.shape[0]
    axes, pos, sign = plane_walls(mesh)
    cand = (Y[:, axes] - pos) * sign if axes.size else np.full((n, 0), np.inf)
    normals = np.zeros((axes.size, 3))
    normals[np.arange(axes.size), axes] = sign
    info = mesh.info
    if is_lobed(mesh):
        W2 = info["W2"]
        dp = W2 / 2 - np.abs(Y[:, 1])
        npl = np.zeros((n, 3))
        npl[:, 1] = -np.sign(Y[:, 1])
        for xc, yc, R in info["cavities"]:
            rel = Y[:, :2] - np.array([xc, yc])
            rho = np.hypot(rel[:, 0], rel[:, 1])
            dd = R - rho
            better = dd > dp
            dp = np.where(better, dd, dp)
            nn = np.zeros((n, 3))
            nn[:, :2] = -rel / np.maximum(rho, 1e-300)[:, None]
            npl[better] = nn[better]
        cand = np.concatenate([cand, dp[:, None]], axis=1)
        nrm_all = np.concatenate([np.broadcast_to(normals, (n, *normals.shape)),
                                  npl[:, None, :]], axis=1)
    else:
        nrm_all = np.broadcast_to(normals, (n, *normals.shape))
    if cand.shape[1] == 0:
        return np.full(n, np.inf), np.zeros((n, 3))
    k = np.argmin(cand, axis=1)
    return cand[np.arange(n), k], nrm_all[np.arange(n), k].copy()
