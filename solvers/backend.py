"""Array backends of the batched core: numpy (the default, with numba kernels) and torch
(float64 or float32, CPU or CUDA, differentiable by reverse mode).

The time stepper, the Stokes solves and the operators are written once; they reach the array
library through the array-API namespace of their inputs (``array_namespace``, from the
maintained ``array-api-compat`` package), so the same code runs on numpy arrays and on torch
tensors. What differs per backend is where the numbers live: the factors that an object builds
once in numpy (eigenvectors, dense Cholesky factors, index tables) are converted to the
backend's arrays by ``on_backend``, a copy of the object whose array attributes are tensors on
the chosen device (kept per object and backend, so a conversion happens once).

    bk = get_backend("torch", device="cpu", dtype="float64")
    solver_t = on_backend(solver, bk)       # the same solver, with tensors inside
    u, p = solver_t.solve(bk.asarray(F))    # differentiable in F

State that changes in a step (the fields, the particle positions) is updated out of place on
torch (``x = x + dx``, ``index_put``, ``where``), in place on numpy: autograd keeps the values a
later backward pass needs, and numpy keeps the views a single pump's objects hold.

torch is optional: ``get_backend("torch")`` raises ``ImportError`` naming ``backend=`` when it
is not installed; nothing imports it otherwise.
"""

from __future__ import annotations

import copy
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
from array_api_compat import array_namespace, device, is_torch_array

__all__ = ["BACKENDS", "DTYPES", "TORCH_DEVICE_TYPES", "Backend", "array_namespace",
           "array_version", "device", "freeze", "finite_rows", "same_as", "snapshot_of",
           "TORCH_CANNOT", "all_known_true", "check_scalar_tensor", "require_gradients",
           "require_support", "supports", "detached", "host_floats", "to_host",
           "get_backend", "is_numpy_array", "namespace", "is_torch_array", "on_backend",
           "own_copy", "replace_rows", "set_rows", "to_numpy"]

BACKENDS = ("numpy", "torch")
DTYPES = ("float64", "float32")


@dataclass(frozen=True)
class Backend:
    """Where the batch's numbers live: ``name`` "numpy" or "torch", ``device`` (torch: "cpu",
    "cuda", "cuda:1", ...; numpy: "cpu") and the floating-point ``dtype`` name."""

    name: str = "numpy"
    device: str = "cpu"
    dtype: str = "float64"

    @property
    def xp(self):
        """The array-API namespace of this backend."""
        if self.name == "numpy":
            import array_api_compat.numpy as xp
        else:
            import array_api_compat.torch as xp
        return xp

    def asarray(self, x, dtype: str | None = None):
        """``x`` (array-like) as this backend's array, floating point in ``dtype`` (default:
        the backend's) unless it holds integers or booleans."""
        if self.name == "numpy":
            a = np.asarray(x)
            return a.astype(dtype or self.dtype, copy=False) if a.dtype.kind in "fc" else a
        import torch
        if is_torch_array(x):
            t = x.to(self.device)
        else:
            a = np.asarray(x)
            # a read-only array (a broadcast view, a cached factor) is copied: torch would
            # share its memory as writable
            t = torch.as_tensor(a if a.flags.writeable else a.copy(), device=self.device)
        if t.is_floating_point():
            t = t.to(getattr(torch, dtype or self.dtype))
        return t


TORCH_DEVICE_TYPES = ("cpu", "cuda")  # devices with data that the torch backend runs on


def get_backend(backend: str | Backend = "numpy", device: str | None = None,
                dtype: str = "float64") -> Backend:
    """The ``Backend`` named by ``backend`` ("numpy" or "torch"), ``device`` and ``dtype``
    ("float64" or "float32"); a clear error for any other value, for a torch backend without
    torch, or for a CUDA device that torch cannot reach."""
    if isinstance(backend, Backend):
        return backend
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r}: must be one of {BACKENDS}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype={dtype!r}: must be one of {DTYPES}")
    if backend == "numpy":
        if device not in (None, "cpu"):
            raise ValueError(f"device={device!r}: the numpy backend runs on 'cpu' only; "
                             "use backend='torch' for another device")
        if dtype != "float64":
            raise ValueError(f"dtype={dtype!r}: the numpy backend computes in float64; "
                             "use backend='torch' for float32")
        return Backend("numpy", "cpu", dtype)
    try:
        import torch
    except ImportError as e:  # the core runs without torch; only this backend needs it
        raise ImportError("backend='torch' needs torch: pip install torch==2.13.0 (CPU) or a "
                          "CUDA build from pytorch.org") from e
    device = device or "cpu"
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device={device!r}: not a torch device ('cpu', 'cuda', 'cuda:0')"
                         ) from e
    if dev.type not in TORCH_DEVICE_TYPES:  # meta, xla...: no data, or not what the kernels use
        raise ValueError(f"device={device!r}: the simulator computes with torch on "
                         f"{' or '.join(TORCH_DEVICE_TYPES)} devices only ('cpu', 'cuda', "
                         "'cuda:0')")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r}: torch sees no CUDA device on this machine; "
                         "use device='cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device={device!r}: torch sees {torch.cuda.device_count()} CUDA "
                         "device(s) on this machine")
    return Backend("torch", str(dev), dtype)


def namespace(*xs):
    """The array namespace of ``xs``: numpy itself for numpy arrays (numpy 2 has the array-API
    names; no wrapper, so the numpy path costs what plain numpy code does: measured 6 % of the
    instructions of a case-V step through array-api-compat's), else array-api-compat's."""
    if type(xs[0]) is np.ndarray and (len(xs) == 1 or all(type(x) is np.ndarray for x in xs)):
        return np
    return array_namespace(*xs)


def is_numpy_array(x) -> bool:
    """Whether ``x`` is a numpy array (an isinstance test: array-api-compat's costs a dozen
    Python calls, and the numpy path asks on every operator apply)."""
    return isinstance(x, np.ndarray)


def to_numpy(x) -> np.ndarray:
    """A numpy array of ``x`` (a torch tensor is detached and copied to the host)."""
    if type(x) is np.ndarray:
        return x
    if is_torch_array(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# what the torch backend does not step, with the reason and the way out: the one table the
# refusals read (``require_support``), the tests skip by and docs/gradients.md lists
TORCH_CANNOT = {
    "stresslet": "dipole='stresslet': the torch backend has no stresslet iteration; use "
                 "dipole 'torque' or 'none', or backend='numpy'",
    "penalty": "hold='penalty': the torch backend holds particles by traps only; use "
               "hold='trap', or backend='numpy'",
    "coupled": "scheme='coupled': the torch backend steps the 'projection' and "
               "'quasi_steady' schemes",
    "pcg": "method='pcg': the torch backend solves Stokes with method='direct' only",
    # not refusals: what the numpy backend does that torch does its own way
    "threads": "the torch backend runs its own threads (no batch split into thread parts)",
}


def supports(backend: Backend, feature: str) -> bool:
    """Whether ``backend`` steps ``feature`` (a key of ``TORCH_CANNOT``)."""
    return not (backend.name == "torch" and feature in TORCH_CANNOT)


def require_gradients(backend: Backend, what: str) -> None:
    """ValueError unless ``backend`` differentiates (torch)."""
    if backend.name == "numpy":
        raise ValueError(f"{what}: needs the torch backend (use_backend('torch'))")


def check_scalar_tensor(name: str, value) -> None:
    """ValueError naming ``name`` unless ``value`` is a 0-d torch tensor."""
    if not is_torch_array(value) or value.ndim != 0:
        raise ValueError(f"{name}: must be a 0-d torch tensor, got {type(value).__name__}")


def all_known_true(mask) -> bool:
    """Whether ``mask`` is known on the host to be all True (a numpy mask; a tensor's values
    are not brought to the host for it: False)."""
    return type(mask) is np.ndarray and bool(mask.all())


def require_support(backend: Backend, feature: str) -> None:
    """ValueError with the reason unless ``backend`` steps ``feature`` (a key of
    ``TORCH_CANNOT``; numpy steps everything)."""
    if backend.name == "torch" and feature in TORCH_CANNOT:
        raise ValueError(TORCH_CANNOT[feature])


def detached(x):
    """``x`` without its autograd graph (a tensor detached; a numpy array as it is)."""
    return x.detach() if is_torch_array(x) else x


def host_floats(values: list) -> list[float]:
    """Python floats of a list of scalars (numpy scalars, or 0-d tensors of one device:
    brought to the host together, in one transfer)."""
    if values and is_torch_array(values[0]):
        import torch

        return torch.stack(values).detach().cpu().tolist()
    return [float(v) for v in values]


def to_host(*arrays) -> tuple:
    """The arrays (each with the batch as its first axis) on the host: numpy arrays as they
    are; tensors in one transfer (flattened per row and joined, in the first one's floating
    dtype, then split back), so that a step's checks cost one synchronisation. Flags come back
    as numbers on torch: read them with ``> 0``."""
    if all(type(x) is np.ndarray for x in arrays):
        return arrays
    import torch

    B = arrays[0].shape[0]
    dtype = next((x.dtype for x in arrays if x.is_floating_point()), torch.float64)
    flat = torch.cat([x.detach().reshape(B, -1).to(dtype) for x in arrays], dim=1)
    host = flat.cpu().numpy()
    out, k = [], 0
    for x in arrays:
        n = int(np.prod(x.shape[1:], dtype=np.int64))
        out.append(host[:, k:k + n].reshape(x.shape))
        k += n
    return tuple(out)


def finite_rows(x, axes: tuple):
    """Per row of ``x`` whether all its entries are finite (B,): on numpy by one reduction
    first (a non-finite or overflowing sum), entry by entry only then; on torch a device
    array (no transfer to the host)."""
    if type(x) is np.ndarray:
        if np.isfinite(x.sum()):
            return np.ones(x.shape[0], dtype=bool)
        return np.all(np.isfinite(x), axis=axes)
    xp = array_namespace(x)
    return xp.all(xp.isfinite(x), axis=axes)


def snapshot_of(x) -> tuple:
    """What ``same_as`` compares ``x`` with later: a copy of a numpy array (which may be
    changed in place), the tensor itself and its change counter on torch (no copy)."""
    if type(x) is np.ndarray:
        return (x.copy(), None)
    return (x, array_version(x))


def same_as(snapshot: tuple | None, x) -> bool:
    """Whether ``x`` holds the values it held at ``snapshot_of`` (numpy: compared; torch: the
    same tensor, not changed in place since)."""
    if snapshot is None:
        return False
    if type(x) is np.ndarray:
        return type(snapshot[0]) is np.ndarray and np.array_equal(snapshot[0], x)
    return snapshot[0] is x and snapshot[1] == array_version(x)


def freeze(x) -> None:
    """Make a numpy array read-only (a value kept beside it stays its own; writes raise). A
    tensor is left as it is: torch counts its in-place changes (``array_version``)."""
    if type(x) is np.ndarray:
        x.flags.writeable = False


def array_version(x) -> int | None:
    """The in-place change counter of a tensor (torch counts every in-place operation on a
    tensor: a value kept beside it, e.g. the next step's convective load of a velocity, is
    that velocity's while the tensor and its counter are the same); None for numpy arrays."""
    return getattr(x, "_version", None)  # torch names it privately; no public accessor


def set_rows(x, rows, value):
    """``x`` with its rows ``rows`` (a slice, indices or a boolean mask of the first axis) set to
    ``value`` (broadcast to those rows): on numpy in place, returning ``x`` itself (the views a
    single pump's objects hold see it; a read-only array is copied first); on torch out of
    place, a new tensor whose other rows
    keep their autograd graph (a reset or a failure of some rows must not cut the gradients of
    the others). Rows covering the whole batch give a fresh tensor: the old graph is
    released, not carried along."""
    if isinstance(x, np.ndarray):
        if not x.flags.writeable:  # a state array the step replaces (read-only): a copy
            x = x.copy()
        x[rows] = value
        return x
    idx = (np.arange(x.shape[0])[rows] if isinstance(rows, slice)
           else np.atleast_1d(np.asarray(rows)))
    if idx.dtype == bool:
        idx = np.nonzero(idx)[0]
    import torch

    value = (value.to(dtype=x.dtype, device=x.device) if is_torch_array(value)
             else torch.as_tensor(np.asarray(value), dtype=x.dtype, device=x.device))
    value = value.broadcast_to((idx.size, *x.shape[1:]))
    if idx.size == x.shape[0] and np.array_equal(idx, np.arange(idx.size)):
        return value.clone()
    return x.index_put((torch.as_tensor(idx, device=x.device),), value)


def replace_rows(x, rows, value):
    """``x`` with its rows ``rows`` set to ``value``, ``x`` itself unchanged (a state is a
    value): a copy on numpy, out of place on torch (``set_rows``: the other rows keep their
    graphs)."""
    return set_rows(x.copy() if isinstance(x, np.ndarray) else x, rows, value)


def own_copy(x):
    """An array whose rows a step may write in place: a copy of a numpy array (the state it
    came from stays as it was), a tensor itself (torch writes rows out of place)."""
    return x.copy() if type(x) is np.ndarray else x


# conversions kept per object: {id(obj): (weakref or obj, {backend: copy})}
_CONVERTED: dict[int, tuple[Any, dict[Backend, Any]]] = {}


def _convert_value(value, bk: Backend, memo: dict):
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "fciub":
            return bk.asarray(value)
        return value
    if isinstance(value, tuple):
        return tuple(_convert_value(v, bk, memo) for v in value)
    if isinstance(value, list):
        return [_convert_value(v, bk, memo) for v in value]
    if getattr(value, "BACKEND_ATTRIBUTES", None) is not None:
        return _convert_object(value, bk, memo)
    return value


def _convert_object(obj, bk: Backend, memo: dict):
    if id(obj) in memo:
        return memo[id(obj)]
    new = copy.copy(obj)
    memo[id(obj)] = new
    for name in obj.BACKEND_ATTRIBUTES:
        if hasattr(obj, name):
            setattr(new, name, _convert_value(getattr(obj, name), bk, memo))
    new.backend = bk
    if hasattr(new, "on_converted"):
        new.on_converted()
    return new


def on_backend(obj, backend: Backend):
    """``obj`` (an object that lists its array attributes in ``BACKEND_ATTRIBUTES``) with those
    attributes, and those of the objects they hold, as ``backend``'s arrays; ``obj`` itself on
    the numpy float64 backend. Converted once per object and backend."""
    bk = get_backend(backend)
    if bk == Backend():
        return obj
    entry = _CONVERTED.get(id(obj))
    if entry is None or entry[0]() is not obj:
        try:
            ref = weakref.ref(obj)
        except TypeError:
            ref = (lambda o: (lambda: o))(obj)
        entry = (ref, {})
        _CONVERTED[id(obj)] = entry
    if bk not in entry[1]:
        entry[1][bk] = _convert_object(obj, bk, {})
    return entry[1][bk]
