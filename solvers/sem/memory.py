"""The memory a spectral-element configuration needs, checked before anything large is
allocated.

``estimate_bytes`` is the one estimate (bytes) every entry point goes through; ``check_memory``
refuses a configuration it does not fit with ``MeshTooLargeError`` (a ``ValueError`` and a
``MemoryError``: the console script answers it with exit status 2 and one line). Where it is
called, each time before the arrays it counts are allocated:

- ``box_mesh`` and ``lobed_mesh``, from the element counts and N, before any array of the mesh's
  size; ``ExtrudedMesh`` (every mesh, however built) before the 3D operators and fields. So
  ``gym.make``, the pumps, ``micropump validate`` and every command that builds a mesh are
  refused there, at once;
- ``StokesSolver`` before the dense Schur factor (part ``"dense_stokes"``; method "auto" then
  falls back to PCG, "direct" raises);
- ``BatchNavierStokes`` before the fields of its B flows (part ``"flows"`` times B: the
  batched pumps, the vector environments).

``memory_terms`` returns the parts, for a mesh of ``K1 x K2 x K3`` elements of order N
(E2 = K1 K2 elements in x1-x2, E = E2 K3):

- ``"mesh"``: the x1-x2 mesh, the operators' metric terms and the FCM node lists, arrays of
  E2 (N+1)^2 values, with the temporaries of their construction;
- ``"operators"``: the assembly of the 2D element matrices (E2 (N+1)^4 stiffness entries and
  3 E2 (N-1)^2 (N+1)^2 divergence entries while they are summed), the assembled sparse 2D
  matrices, the 3D element mass (E (N+1)^3 values) and the dense 1D factors of every
  tensor-product direction ((K N)^2 values each: stiffness, interpolation, pressure matrices,
  eigenvectors);
- ``"factorizations"``: the fast-diagonalisation solvers (two Helmholtz, one pressure): on a box
  the eigenvalue tables, on a curved (non tensor-product) mesh the sparse LU factors of the x3
  modes;
- ``"flows"``: per flow (times ``batch``) the velocity and pressure fields, the BDF/EXT
  histories, a snapshot and a step's temporaries;
- ``"dense_stokes"``: the dense Cholesky factor of the Stokes pressure Schur complement
  (8 n_p^2 bytes, n_p = E (N-1)^3 pressure unknowns, growing as the square of the mesh) and
  the work arrays of its build. ``StokesSolver(method="auto")`` builds it for the quasi-steady
  and coupled schemes only while it fits ``DIRECT_STOKES_MAX_BYTES`` (defined here for it,
  256 MiB), so on large meshes it is the other parts that grow.

The tuning numbers below were measured (peak RSS over the RSS after the imports and a warm-up;
the reduced and paper presets of cases II and V, the gear channel, box meshes up to
96 x 24 x 16 elements at N = 4 and 48 x 12 x 4 at N = 8, batches of 4 and 8): the estimate is
0.9 to 1.8 times the measured peak on meshes of 50 MB and more. Not counted: the interpreter and
its libraries (about 0.2 GiB, resident before any check), the FCM particles (a few arrays of
nodes x particles) and meshes cached earlier in the process.

The limit is ``MEMORY_SAFETY_FRACTION`` of the memory available now (``available_bytes``:
``MemAvailable`` of ``/proc/meminfo``, lowered to the free part of a cgroup memory limit;
``os.sysconf`` where there is no ``/proc``). The environment variable ``MICROPUMP_MEMORY_LIMIT``
replaces it: a size in bytes, or with a binary suffix K, M, G or T (``"8G"``: 8 GiB), taken as
it is; ``"off"`` (or ``"inf"``) turns the check off.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Sequence

__all__ = ["ASSEMBLY_BYTES_PER_ENTRY", "BOX_FACTOR_FIELDS", "BYTES_PER_GIB", "DENSE1D_ARRAYS",
           "DENSE_BUILD_CHUNK_FACTOR", "DIRECT_BUILD_CHUNK_BYTES", "DIRECT_STOKES_MAX_BYTES",
           "ELEMENT3D_ARRAYS", "FLOW_PRESSURE_FIELDS", "FLOW_VELOCITY_FIELDS",
           "LU_BUILD_BYTES_PER_NONZERO", "LU_BYTES_PER_NONZERO", "LU_FILL_EXPONENT",
           "LU_FILL_HELMHOLTZ", "LU_FILL_PRESSURE", "MEMORY_LIMIT_ENV", "MEMORY_SAFETY_FRACTION",
           "MESH2D_ARRAYS", "MeshTooLargeError", "SPARSE_BYTES_PER_NONZERO", "available_bytes",
           "check_memory", "estimate_bytes", "memory_limit", "memory_terms"]

# -- tuning numbers (measured: see the module docstring) -----------------------------------
MEMORY_SAFETY_FRACTION = 0.9  # share of the available memory a configuration may plan to use
MEMORY_LIMIT_ENV = "MICROPUMP_MEMORY_LIMIT"  # override of the limit (bytes, K/M/G/T, "off")
MESH2D_ARRAYS = 40  # 8-byte arrays of E2 (N+1)^2 values: x1-x2 mesh, metric copies, FCM nodes
ASSEMBLY_BYTES_PER_ENTRY = 40  # 2D element-matrix entries while assembled (COO, sums, csr)
SPARSE_BYTES_PER_NONZERO = 16  # a stored sparse nonzero (value, index) with its share of copies
ELEMENT3D_ARRAYS = 2  # 8-byte arrays of E (N+1)^3 values: the 3D element mass and a copy
DENSE1D_ARRAYS = 16  # 8-byte (K N)^2 arrays per tensor direction (operators, eigenvectors)
BOX_FACTOR_FIELDS = 2.0  # box fast diagonalisation: eigenvalue tables, in velocity fields
# sparse LU of the x3 modes (curved meshes; SuperLU, MMD ordering), measured on lobed meshes
# with N = 4 and 6 and 432 to 10,584 2D unknowns n: LU nonzeros per matrix nonzero
# max(1, LU_FILL_HELMHOLTZ log2(n) / N) for the Helmholtz blocks and
# max(1, LU_FILL_PRESSURE n^LU_FILL_EXPONENT / N) for the pressure blocks
LU_FILL_HELMHOLTZ = 0.7
LU_FILL_PRESSURE = 1.4
LU_FILL_EXPONENT = 0.3
LU_BYTES_PER_NONZERO = 12  # a stored LU nonzero (value, row index)
LU_BUILD_BYTES_PER_NONZERO = 20  # the largest factorization's work arrays, per LU nonzero
FLOW_VELOCITY_FIELDS = 16  # velocity fields (3 components) per flow: state, histories, snapshot,
#                            a step's temporaries
FLOW_PRESSURE_FIELDS = 4  # pressure fields per flow
DENSE_BUILD_CHUNK_FACTOR = 2.0  # the chunked assembly of the dense Schur complement, per chunk
BYTES_PER_GIB = 2**30
_SUFFIXES = {"": 1, "B": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


class MeshTooLargeError(ValueError, MemoryError):
    """A configuration whose estimated memory exceeds what this machine has available; raised
    before anything large is allocated. ``estimate`` and ``limit`` are in bytes."""

    def __init__(self, message: str, estimate: int = 0, limit: int = 0) -> None:
        super().__init__(message)
        self.estimate, self.limit = int(estimate), int(limit)

    def __reduce__(self):  # pickled whole: raised in a worker process, re-raised in the parent
        return (type(self), (str(self), self.estimate, self.limit))


# Memory budget of one dense Schur-complement factor, 8 n_p^2 bytes (n_p pressure unknowns):
# 256 MiB admits n_p <= 5792. The pumps' reduced meshes fit with a wide margin (peristaltic box,
# 12 x 3 x 2 elements at N = 4, n_p = 1944: 30 MB; gear channel lobed_mesh(N=4), n_p = 2592:
# 54 MB); their "paper" presets (N = 6: n_p = 9000 and 12000) would need 648 MB and 1.15 GB and
# use PCG. The budget also bounds the one-off cost, which grows as n_p^3 (Cholesky: n_p^3 / 3
# flops, about 3 s on one core at the limit; 0.4 s for the reduced box), so that a single steady
# solve on a large mesh does not wait for a factor it will not reuse. While building, the 2D work
# arrays come on top: the x3-mode blocks (16 nz n_p2^2 bytes), one dense 2D matrix and its
# triangular solves (8 n2 (n2 + 3 n_p2) bytes) and DIRECT_BUILD_CHUNK_BYTES; a few per cent of
# the factor on the pump meshes (3 MB against 30 MB), comparable to it only with a single x3
# element at N = 3.
DIRECT_STOKES_MAX_BYTES = 256 * 2**20
DIRECT_BUILD_CHUNK_BYTES = 32 * 2**20  # rows of S assembled at a time (temporary block)


def _counts(elements: int | Sequence[int]) -> tuple[int, int, int]:
    if isinstance(elements, numbers.Real) and not isinstance(elements, bool):
        if elements != int(elements) or elements < 1:
            raise ValueError(f"elements={elements!r}: an element count must be an integer >= 1")
        k = max(1, round(int(elements) ** (1 / 3)))  # a cube of the same count
        return k, k, max(1, math.ceil(int(elements) / (k * k)))
    ks = tuple(int(k) for k in elements)
    if len(ks) != 3 or min(ks) < 1:
        raise ValueError(f"elements={elements!r}: need three element counts >= 1 (x1, x2, x3)")
    return ks  # type: ignore[return-value]


def memory_terms(elements: int | Sequence[int], N: int, batch: int = 1,
                 scheme: str | None = None, direct: bool | None = None,
                 curved: bool = False) -> dict[str, int]:
    """The estimated memory (bytes) of a mesh and what is built on it, by part (see the module
    docstring): ``"mesh"``, ``"operators"``, ``"factorizations"``, ``"flows"``,
    ``"dense_stokes"``.

    :param elements: element counts (K1, K2, K3) along x1, x2, x3, or the total count (taken
        as a cube).
    :param N: the polynomial order.
    :param batch: flows advanced together (``BatchNavierStokes``), >= 1.
    :param scheme: the time scheme (``solvers.sem.SCHEMES``); ``None``: not known yet (a mesh
        constructor), no dense Stokes factor counted: ``StokesSolver`` checks its own before
        building it. ``"coupled"`` holds two dense factors (BDF1 and BDF2).
    :param direct: the dense Stokes factor: ``True`` always counted (``method="direct"``),
        ``False`` never, ``None`` as ``StokesSolver(method="auto")`` decides (when it fits
        ``DIRECT_STOKES_MAX_BYTES``, for the quasi-steady and coupled schemes).
    :param curved: the x1-x2 mesh is not a tensor product (the lobed channel): sparse LU
        factors of the x3 modes instead of a full fast diagonalisation.
    """
    K1, K2, K3 = _counts(elements)
    N = int(N)
    n1, m = N + 1, max(N - 1, 1)
    E2 = K1 * K2
    E = E2 * K3
    n2, nz = E2 * N * N, K3 * N  # free velocity nodes (an upper bound), x1-x2 and x3
    np2, npz = E2 * m * m, K3 * m  # pressure unknowns, x1-x2 and x3
    velocity = 8 * 3 * n2 * nz  # one velocity field (3 components), bytes
    pressure = 8 * np2 * npz
    terms = {"mesh": 8 * MESH2D_ARRAYS * E2 * n1 * n1}
    nnz_a2 = n2 * (N + 2) ** 2  # assembled 2D stiffness
    nnz_e2 = np2 * 9 * m * m  # 2D pressure operators (Ep, Mp)
    nnz_2d = nnz_a2 + 3 * np2 * n1 * n1 + 2 * nnz_e2
    dims = [K3] if curved else [K1, K2, K3]
    terms["operators"] = (ASSEMBLY_BYTES_PER_ENTRY * E2 * (n1**4 + 3 * m * m * n1 * n1)
                          + SPARSE_BYTES_PER_NONZERO * nnz_2d
                          + 8 * ELEMENT3D_ARRAYS * E * n1**3
                          + sum(8 * DENSE1D_ARRAYS * (k * N) ** 2 for k in dims))
    if curved:
        h_fill = max(1.0, LU_FILL_HELMHOLTZ * math.log2(max(n2, 2)) / N)
        p_fill = max(1.0, LU_FILL_PRESSURE * np2**LU_FILL_EXPONENT / N)
        nnz_h = nz * n2 * (N + 2) ** 2 * h_fill  # one Helmholtz solver (of two: BDF1, BDF2)
        nnz_p = npz * np2 * 9 * m * m * p_fill
        terms["factorizations"] = int(LU_BYTES_PER_NONZERO * (2 * nnz_h + nnz_p)
                                      + LU_BUILD_BYTES_PER_NONZERO * max(nnz_h, nnz_p))
    else:
        terms["factorizations"] = int(BOX_FACTOR_FIELDS * velocity + pressure)
    terms["flows"] = int(batch) * (FLOW_VELOCITY_FIELDS * velocity
                                   + FLOW_PRESSURE_FIELDS * pressure)
    n_p = np2 * npz
    factor = 8 * n_p * n_p
    if direct is None:
        direct = scheme in ("quasi_steady", "coupled") and factor <= DIRECT_STOKES_MAX_BYTES
    dense = 0
    if direct:
        chunk = min(DIRECT_BUILD_CHUNK_BYTES, factor)
        # the factor; while it is built: the 2 nz mode blocks (np2 x np2) and a copy, one dense 2D
        # Helmholtz matrix with its triangular solves (n2 x 3 np2, twice), the chunk
        build = 32 * nz * np2 * np2 + 8 * n2 * (n2 + 6 * np2) + DENSE_BUILD_CHUNK_FACTOR * chunk
        dense = int((2 if scheme == "coupled" else 1) * factor + build)
    terms["dense_stokes"] = dense
    return terms


def estimate_bytes(elements: int | Sequence[int], N: int, batch: int = 1,
                   scheme: str | None = None, direct: bool | None = None,
                   curved: bool = False) -> int:
    """The estimated peak memory (bytes) of a mesh of ``elements`` (K1, K2, K3) of order ``N``,
    its operators and factorizations, ``batch`` flows and, where it is built, the dense Stokes
    factor: the sum of ``memory_terms`` (same arguments). Not included: the interpreter and its
    libraries, the FCM particles (a few arrays of nodes x particles) and meshes cached earlier."""
    return int(sum(memory_terms(elements, N, batch, scheme, direct, curved).values()))


def _parse_size(text: str) -> int | None:
    """Bytes of a size such as ``"8G"``, ``"512M"``, ``"1e9"`` (binary suffixes, an optional
    trailing ``B`` or ``iB``); None for ``"off"`` or ``"inf"``."""
    s = text.strip().upper()
    if s in ("OFF", "INF", "NONE"):
        return None
    s = s.removesuffix("IB") if s.endswith("IB") else s.removesuffix("B") if s[:-1] else s
    unit = s[-1:] if s[-1:] in _SUFFIXES and s[-1:].isalpha() else ""
    try:
        value = float(s[: len(s) - len(unit)])
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{MEMORY_LIMIT_ENV}={text!r}: must be a size in bytes > 0, with an "
                         "optional suffix K, M, G or T (e.g. 8G), or 'off'")
    return int(value * _SUFFIXES[unit])


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def available_bytes() -> int:
    """The memory (bytes) this machine has available now: ``MemAvailable`` of
    ``/proc/meminfo`` (``os.sysconf`` available pages where there is none), lowered to what a
    cgroup memory limit (v2 ``memory.max``, v1 ``memory.limit_in_bytes``) leaves free."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 2**62  # unknown: do not refuse
    for limit_path, usage_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit, usage = _read_int(limit_path), _read_int(usage_path)
        if limit is not None and usage is not None and limit < 2**60:
            avail = min(avail, max(limit - usage, 0))
    return int(avail)


def memory_limit() -> tuple[int | None, str]:
    """The bytes a configuration may use and where that number comes from: ``MEMORY_SAFETY_
    FRACTION`` of ``available_bytes()``, or ``MICROPUMP_MEMORY_LIMIT`` (None: check off)."""
    text = os.environ.get(MEMORY_LIMIT_ENV)
    avail = available_bytes()
    if text is not None and text.strip():
        return _parse_size(text), (f"{MEMORY_LIMIT_ENV}={text.strip()}; {_gib(avail)} "
                                   "available on this machine")
    return int(MEMORY_SAFETY_FRACTION * avail), (
        f"{MEMORY_SAFETY_FRACTION:.0%} of the {_gib(avail)} available on this machine")


def _gib(n: float) -> str:
    return f"{n / BYTES_PER_GIB:.3g} GiB"


def check_memory(elements: int | Sequence[int], N: int, batch: int = 1,
                 scheme: str | None = None, direct: bool | None = None, curved: bool = False,
                 parts: Sequence[str] | None = None, what: str | None = None,
                 lower: str | None = None) -> int:
    """Raise ``MeshTooLargeError`` unless the estimated memory of the configuration (the
    arguments of ``memory_terms``) fits the limit (``memory_limit``); returns the estimate
    (bytes).

    :param parts: the terms of ``memory_terms`` about to be allocated (default: all); a later
        check (the batch of flows, the dense Stokes factor) counts only its own part, what was
        built before is already out of the available memory.
    :param what: how the message names the configuration (default: the mesh).
    :param lower: which parameter the message says to lower (default: the element counts or
        N).
    """
    limit, source = memory_limit()
    terms = memory_terms(elements, N, batch, scheme, direct, curved)
    need = int(sum(v for k, v in terms.items() if parts is None or k in parts))
    if limit is None or need <= limit:
        return need
    K = _counts(elements)
    mesh = f"mesh {K[0]} x {K[1]} x {K[2]} elements ({math.prod(K):,}), N={int(N)}"
    what = what or mesh
    counted = [k for k in terms if parts is None or k in parts]
    big = max(counted, key=lambda k: terms[k])
    largest = f" (largest part: {big}, {_gib(terms[big])})" if len(counted) > 1 else ""
    lower = lower or "lower the element counts (elements) or the polynomial order N"
    raise MeshTooLargeError(
        f"{what}: needs an estimated {_gib(need)} of memory{largest}, more than the "
        f"{_gib(limit)} it may use ({source}); {lower} (or set {MEMORY_LIMIT_ENV})", need, limit)
