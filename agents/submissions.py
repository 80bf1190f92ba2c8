"""What the leaderboard scores, by kind of run folder, and how each is read as data
(docs/leaderboard.md, "How to submit"; the threat model of docs/reliability.md: a folder
handed in is data, never code).

A run folder holds ``meta.json`` (``algo``, ``env_id``, ``env_kwargs``, ``seed``,
``steps_done``, ...) and the policy's weights; meta.json's ``backend`` (and ``algo``) says
which kind it is (``kind_of``):

- ``"sb3"`` (or no ``backend``): a stable-baselines3 or sb3-contrib model of any algorithm
  class (``policy_files.algorithm_class``: TD3, A2C, DDPG, TQC, TRPO, RecurrentPPO, ...):
  ``model.zip`` and ``vecnormalize.json``, each listed with its SHA-256 in meta.json
  ``saved.files``, loaded weights-only by ``agents.policy_files``. ``save_sb3_run`` writes
  such a folder from a model trained by any code.
- ``"rllib"``: an RLlib checkpoint, its module's weights read as data (``agents.rllib``).
- ``algo: "apg"``: a folder of ``micropump train apg`` (``agents.apg``): ``policy.pt`` read by
  ``torch.load(weights_only=True)`` (tensors and plain containers) into the project's MLP;
  the record in it must be of the same training as meta.json (its run id), and the file the
  one meta.json ``saved.files`` lists; a run from before that record (no ``saved``) is
  scored with a note that its weights have no record (``unrecorded_weights``).
- ``"callable"``: a plain policy, ``module:function`` (meta.json ``callable``), a factory
  ``function(weights, observation_space, action_space, **policy_kwargs) -> policy`` with
  ``policy(obs) -> action`` for one environment (and an optional ``reset()`` called at the
  start of each episode), ``weights`` the arrays of the folder's ``weights.npz`` (read with
  ``allow_pickle=False``, each array no larger than its header claims; {} without one),
  ``policy_kwargs`` meta.json's (JSON). The safe rule (``resolve_callable``): the module is
  imported only when the person who runs the leaderboard names the same ``module:function``
  (``micropump leaderboard --callable``) or it is one of the project's
  (``BUILTIN_CALLABLES``: ``agents.submissions:mlp_policy``, a plain MLP from its weights);
  it must come from the installed environment: every part of its dotted name (each parent
  package and the module) is located without importing anything, and one whose file lies in
  a handed-in folder, beside one (in the folder that holds it) or in the current directory
  (which python puts on ``sys.path``) is refused before anything of it runs, granted or not
  (no grant is offered for it). A name is ``package.module:function``, never a path. Once
  imported, the module must be the file located; its errors (``SystemExit`` too) refuse its
  run. ``save_callable_run`` writes such a folder.
- ``"torchscript"``: refused (``TORCHSCRIPT_REFUSAL``). A TorchScript file is a program:
  ``torch.jit.load`` runs its code, which may call any operator registered with torch
  (reading files among them), and PyTorch's own security policy asks that a model file be
  treated as code. Its weights-only alternative is the callable route: the weights as
  arrays (``weights.npz``), the architecture an installed function (``mlp_policy`` for a
  plain MLP).

How interaction is counted (``interaction``): ``steps_done`` is every environment step the
training simulated (each of the B environments of a batch counts; for a gradient method,
every forward control interval and every re-run of one, such as a restarted episode or a
line search); monitoring evaluations that neither train nor choose the policy handed in are
not counted. Beside it: ``backward_passes`` (backpropagations through the simulator: APG's
updates; 0 for the model-free RL backends, which never differentiate it; a callable's
meta.json may record its own) and ``wall_s`` (the training's wall time, as meta.json records
it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import io
import json
import os
import re
import sys

import numpy as np

from solvers.io import replace_atomic, sha256_file, write_json_atomic

from .policy_files import (
    MAX_NET_WIDTH,
    MAX_POLICY_FILE_BYTES,
    MAX_SHOWN_CHARS,
    finite_number,
    read_checked,
    read_npz,
    shown,
    write_statistics,
)

__all__ = ["ALGO_NAME", "APG_RECIPE_KEYS", "BUILTIN_CALLABLES", "CALLABLE_WEIGHTS", "KINDS",
           "MAX_WEIGHT_ARRAYS", "TORCHSCRIPT_REFUSAL", "ResolvedCallable", "apg_identity",
           "callable_identity", "check_algo_name", "interaction", "kind_of", "load_apg",
           "load_callable", "mlp_policy", "read_weights", "resolve_callable", "save_callable_run",
           "save_sb3_run", "unrecorded_weights"]

KINDS = ("sb3", "rllib", "apg", "callable")
# the project's own factories: imported without being named on the command line
BUILTIN_CALLABLES = ("agents.submissions:mlp_policy",)
CALLABLE_WEIGHTS = "weights.npz"  # a callable's weights: numeric arrays, no pickles
MAX_WEIGHT_ARRAYS = 4096  # arrays in weights.npz (an MLP has two a layer)
# an algorithm's name as the table shows it (a callable's own name: letters, digits, - _ . +)
ALGO_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,39}")
_IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
_CALLABLE_NAME = re.compile(rf"({_IDENT}(?:\.{_IDENT})*):({_IDENT})")
# APG's options that make its recipe (meta.json's keys; its seed, device and evaluation
# schedule are not the recipe)
APG_RECIPE_KEYS = ("num_envs", "horizon", "lr", "hidden", "grad_clip", "obs_grad", "normalize",
                   "episode_steps", "dtype")
APG_POLICY_FORMAT = "micropump-apg-policy-v1"
TORCHSCRIPT_REFUSAL = (
    "a TorchScript file is a program (torch.jit.load runs its code, which may call any "
    "operator torch registers, file reads among them): it is not loaded from a handed-in "
    "folder; save the weights as arrays (weights.npz) and name an installed callable "
    "(agents.submissions:mlp_policy for a plain MLP; docs/leaderboard.md, How to submit)")
OBS_EPS, OBS_CLIP = 1e-8, 10.0  # mlp_policy's observation normalization (as VecNormalize)


def kind_of(meta: dict) -> str:
    """The kind (``KINDS``) of a run from its meta.json; ValueError for a backend that is not
    scored (a TorchScript one: ``TORCHSCRIPT_REFUSAL``) or unknown."""
    backend = meta.get("backend", "sb3")
    if backend == "torchscript":
        raise ValueError(TORCHSCRIPT_REFUSAL)
    if backend == "sb3" and meta.get("algo") == "apg":
        return "apg"
    if backend in ("sb3", "rllib", "callable"):
        return backend
    raise ValueError(f"meta.json backend {shown(backend)}: must be one of sb3 (also sb3-contrib), "
                     "rllib or callable (an APG run: algo apg)")


def check_algo_name(algo) -> str:
    """``algo`` if it is a name the table can show (``ALGO_NAME``), else ValueError."""
    if not isinstance(algo, str) or not ALGO_NAME.fullmatch(algo):
        raise ValueError(f"meta.json algo={shown(algo)}: must be a name of 1 to 40 letters, digits "
                         "and - _ . + (the agent's name on the table)")
    return algo


def _count(meta: dict, key: str) -> int | None:
    v = meta.get(key)
    return int(v) if isinstance(v, int) and not isinstance(v, bool) and v >= 0 else None


def interaction(meta: dict, kind: str) -> dict:
    """How much a run interacted with the simulator (the module docstring): ``env_steps``
    (meta.json ``steps_done``), ``backward_passes`` (through the simulator; None where the
    run does not say) and ``wall_s`` (the training's wall time in seconds, or None)."""
    if kind == "apg":
        backward = _count(meta, "updates")  # one backpropagation through the simulator each
    elif kind in ("sb3", "rllib"):
        backward = 0  # model-free: the simulator is never differentiated
    else:
        backward = _count(meta, "backward_passes")
    wall = finite_number(meta.get("wall_s"))  # (an int of 400 digits is no float)
    wall = wall if wall is not None and wall >= 0 else None
    return {"env_steps": _count(meta, "steps_done"), "backward_passes": backward,
            "wall_s": wall}


def _listed_sha(meta: dict, name: str, meta_path: str) -> str | None:
    """The SHA-256 meta.json ``saved.files`` lists for ``name`` (None where it lists none);
    ValueError for a value that is not one."""
    saved = meta.get("saved")
    files = saved.get("files") if isinstance(saved, dict) else None
    if not isinstance(files, dict) or name not in files:
        return None
    digest = files[name]
    if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise ValueError(f"{meta_path!r}: saved.files {name}={digest!r}: not a SHA-256")
    return digest


# -- APG ------------------------------------------------------------------------------------
def _apg_record(path: str, meta: dict) -> tuple[dict, str]:
    """(the record of ``policy.pt``, its SHA-256): the file checked (a regular file below
    ``MAX_POLICY_FILE_BYTES``, the SHA-256 meta.json ``saved.files`` lists where it lists
    one), read by ``torch.load(weights_only=True)``, of the APG format and of the training
    meta.json describes (run id, env id and arguments)."""
    import torch

    file = os.path.join(path, "policy.pt")
    meta_path = os.path.join(path, "meta.json")
    digest = _listed_sha(meta, "policy.pt", meta_path)
    if digest is None and "saved" in meta:
        # a run of the record (micropump train apg lists policy.pt in saved.files) must list
        # its policy: only runs from before the record, which have no saved at all, go without
        raise ValueError(f"{meta_path!r}: saved={shown(meta['saved'])} lists no SHA-256 of "
                         "policy.pt (saved.files): the weights cannot be told from another "
                         "run's")
    data = read_checked(file, MAX_POLICY_FILE_BYTES, digest, meta_path)
    try:
        rec = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # the restricted unpickler refuses anything but tensors
        raise ValueError(f"{file!r}: not weights only ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(rec, dict) or rec.get("format") != APG_POLICY_FORMAT:
        got = shown(rec.get("format")) if isinstance(rec, dict) else type(rec).__name__
        raise ValueError(f"{file!r}: not an APG policy (format {got}, not "
                         f"{APG_POLICY_FORMAT})")
    for key in ("run_id", "env_id", "env_kwargs"):
        if not _same_json(rec.get(key), meta.get(key)):
            raise ValueError(f"{file!r}: of another training (its {key} {shown(rec.get(key))}, "
                             f"meta.json's {shown(meta.get(key))})")
    return rec, hashlib.sha256(data).hexdigest()


def _same_json(a, b) -> bool:
    """Whether ``a`` and ``b`` are the same JSON value (False where either is not JSON: a
    record may hold a tensor where meta.json has a string)."""
    try:
        return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    except (TypeError, ValueError):
        return False


def unrecorded_weights(meta: dict, kind: str) -> str | None:
    """A note for a run scored without a record of its weights (None for the others): an
    APG run of ``micropump train apg`` from before it listed the SHA-256 of ``policy.pt`` in
    meta.json ``saved.files`` (the shipped ones among them); its policy.pt is checked to be of
    its training (the run id inside it) but an edit of its weights cannot be seen."""
    if kind == "apg" and "saved" not in meta:
        return ("no record of its weights: meta.json lists no SHA-256 of policy.pt (a run "
                "from before micropump train apg recorded one); policy.pt is of its training "
                "by its run id, but an edit of its weights cannot be told")
    return None


def apg_identity(path: str, meta: dict) -> str:
    """The SHA-256 of an APG run's ``policy.pt``, once it is checked (``_apg_record``)."""
    return _apg_record(path, meta)[1]


def load_apg(path: str, meta: dict, observation_space, action_space):
    """The deterministic policy of an APG run folder (``agents.apg.APGActor``: numpy
    observations (B, d) -> actions (B, n)) built from ``policy.pt``'s configuration, checked
    against the environment's spaces before anything is allocated."""
    import torch

    from .apg import MAX_POLICY_BYTES, APGActor, make_policy, policy_bytes

    rec, _ = _apg_record(path, meta)
    file = os.path.join(path, "policy.pt")
    cfg = rec.get("policy_config")
    n_obs = int(np.prod(observation_space.shape))
    n_act = int(np.prod(action_space.shape))
    hidden = cfg.get("hidden") if isinstance(cfg, dict) else None
    dtype = rec.get("policy_dtype", "float64")
    if not isinstance(cfg, dict) or cfg.get("obs_dim") != n_obs or \
            cfg.get("act_dim") != n_act or not isinstance(cfg.get("normalize"), bool) or \
            not isinstance(hidden, list) or not all(
                isinstance(h, int) and not isinstance(h, bool) and 0 < h <= MAX_NET_WIDTH
                for h in hidden) or dtype not in ("float32", "float64"):
        raise ValueError(f"{file!r}: its policy_config {shown(cfg)} is not an MLP of this "
                         f"environment ({n_obs} observations, {n_act} actions)")
    if policy_bytes(n_obs, n_act, hidden, dtype) > MAX_POLICY_BYTES:
        raise ValueError(f"{file!r}: hidden={shown(hidden)}: over the size of an APG policy")
    module = make_policy(n_obs, n_act, hidden, cfg["normalize"], dtype=dtype)
    state = rec.get("policy")
    try:
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor)
                                                  for v in state.values()):
            raise TypeError("not a state dict of tensors")
        module.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{file!r}: not the weights of its policy_config "
                         f"({str(exc).splitlines()[0]})") from None
    return APGActor(module, {k: v for k, v in rec.items() if k != "policy"})


# -- plain callables ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ResolvedCallable:
    """A callable a run names, located: ``name`` (``module:function``), its module's source
    file ``origin`` and that file's SHA-256 (part of the run's identity: an edited module is
    another policy)."""

    name: str
    module: str
    function: str
    origin: str
    module_sha256: str


def _inside(path: str, folder: str) -> bool:
    """Whether ``path`` is ``folder`` or lies in it (both resolved: links followed)."""
    rel = os.path.relpath(os.path.realpath(path), os.path.realpath(folder))
    return rel != os.pardir and not rel.startswith(os.pardir + os.sep)


def _find_spec(name: str, path: list[str] | None):
    """The spec of ``name`` as the import system finds it, without importing anything: a
    top-level name (``path`` None) by ``importlib.util.find_spec``, which imports nothing for
    one; a submodule by asking each finder of ``sys.meta_path`` with the search locations
    ``path`` of its parent, as importlib does once it has imported the parent (here the parent
    is only located: ``importlib.util.find_spec("a.b.c")`` would import ``a`` and ``a.b``,
    running their ``__init__.py``)."""
    if path is None:
        return importlib.util.find_spec(name)
    for finder in sys.meta_path:
        find = getattr(finder, "find_spec", None)
        spec = find(name, path, None) if find is not None else None
        if spec is not None:
            return spec
    return None


def _locate(module: str) -> list:
    """The spec of each dotted prefix of ``module``, parents first, located without running
    any of them (a module imported already: its own spec); None last where a prefix is not
    found (or is not a module of that name: ``__main__`` is the running program)."""
    parts = module.split(".")
    specs: list = []
    path = None
    for i in range(len(parts)):
        name = ".".join(parts[:i + 1])
        loaded = sys.modules.get(name)
        if loaded is not None:
            spec = getattr(loaded, "__spec__", None)
        elif i > 0 and path is None:  # the parent is not a package: it has no submodules
            spec = None
        else:
            spec = _find_spec(name, path)
        if spec is None or spec.name != name:
            return [*specs, None]
        specs.append(spec)
        where = getattr(loaded, "__path__", None) if loaded is not None else \
            spec.submodule_search_locations
        path = None if where is None else list(where)
    return specs


def _refused_place(spec, depth: int, untrusted) -> str | None:
    """Why the module ``spec`` (at ``depth`` in its dotted name: 0 the top-level package) may
    not be imported, or None: its file lies in a handed-in folder, beside one (in the folder
    that holds it: files handed in with it), or in the current directory (which python puts
    on ``sys.path``: it is not the installed environment). A namespace package has no file
    and runs nothing; its submodules are checked themselves."""
    origin = spec.origin
    if not spec.has_location or not origin or not os.path.isabs(origin):
        return None
    for folder in untrusted:
        if _inside(origin, folder):
            return f"in the handed-in folder {folder}"
    for folder in untrusted:
        holder = os.path.dirname(os.path.realpath(folder))
        if _inside(origin, holder):
            return f"beside the handed-in folder {folder} (in {holder}, which holds it)"
    # the sys.path entry it was found in: above the file by its depth (a package's origin is
    # its __init__.py, one level further down)
    entry = origin
    for _ in range(depth + 1 + (spec.submodule_search_locations is not None)):
        entry = os.path.dirname(entry)
    try:
        cwd = os.path.realpath(os.getcwd())
    except OSError:  # (a current directory removed: nothing is found in it)
        cwd = None
    if os.path.realpath(entry) == cwd:
        return (f"in the current directory {entry} (python puts it on sys.path; it is not "
                "the installed environment)")
    return None


def resolve_callable(name, granted=(), untrusted=()) -> ResolvedCallable:
    """Locate the callable ``name`` a run's meta.json names, by the safe rule of the module
    docstring: ``name`` is ``package.module:function``; each of its dotted parts is located
    without being imported (``importlib``'s finders, nothing of it run) and none may lie in a
    folder of ``untrusted`` (the handed-in run folders), beside one (in the folder holding
    it), or in the current directory; the module has a source file; and the name is one of
    ``BUILTIN_CALLABLES`` (the project's own, exempt from the place rules: imported with
    the project) or among ``granted`` (the names the person running the leaderboard gave; a
    name refused for its place is refused whether granted or not, and no grant is offered
    for it). ValueError of one line saying which check failed."""
    if not isinstance(name, str) or not _CALLABLE_NAME.fullmatch(name):
        raise ValueError(f"callable {shown(name)}: not a module:function name (package.module:"
                         "function; a file path is not one: code in a handed-in folder is "
                         "never imported)")
    module, function = _CALLABLE_NAME.fullmatch(name).groups()
    if name in BUILTIN_CALLABLES:  # this package's: imported already with the project
        origin = importlib.import_module(module).__file__
        return ResolvedCallable(name, module, function, origin,
                                hashlib.sha256(read_checked(origin, MAX_POLICY_FILE_BYTES))
                                .hexdigest())
    try:
        specs = _locate(module)
    except (ImportError, ValueError, OSError, AttributeError, TypeError) as exc:  # a finder
        raise ValueError(f"callable {name}: module {module!r} is not importable "
                         f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    for depth, spec in enumerate(specs):
        where = None if spec is None else _refused_place(spec, depth, untrusted)
        if where is not None:
            raise ValueError(f"callable {name}: module {spec.name!r} is {spec.origin}, {where}: "
                             "code handed in with a run is never imported (install the "
                             "package that holds it; docs/leaderboard.md, How to submit)")
    spec = specs[-1]
    if spec is None:
        raise ValueError(f"callable {name}: module {module!r} is not importable from the "
                         "installed environment")
    origin = spec.origin
    if not spec.has_location or not origin or not os.path.isabs(origin) or \
            not os.path.isfile(origin):
        raise ValueError(f"callable {name}: module {module!r} has no source file "
                         f"({origin!r}): a callable is a function of an installed module")
    if name not in set(granted):
        raise ValueError(f"callable {name}: named by the run's meta.json; code a folder names "
                         f"is imported only when you name it too (micropump leaderboard "
                         f"--callable {name})")
    return ResolvedCallable(name, module, function, origin,
                            hashlib.sha256(read_checked(origin, MAX_POLICY_FILE_BYTES))
                            .hexdigest())


def read_weights(data: bytes, path: str) -> dict[str, np.ndarray]:
    """The arrays of a ``weights.npz`` (its bytes ``data``, checked already), read as data
    (``policy_files.read_npz``): numeric arrays only (no pickles, no objects), at most
    ``MAX_WEIGHT_ARRAYS`` of them, at most ``MAX_POLICY_FILE_BYTES`` uncompressed in all (a
    compressed archive could expand without bound) and each no larger than its header says
    (a header may claim any shape). Read-only: the B policies of an evaluation share them."""
    return read_npz(data, path, "biuf", MAX_POLICY_FILE_BYTES, MAX_WEIGHT_ARRAYS)


def _callable_weights(path: str, meta: dict) -> tuple[bytes | None, str | None]:
    """(the bytes of the folder's weights.npz, their SHA-256), checked against meta.json
    ``saved.files``; (None, None) where the run has no weights (neither file nor record)."""
    file, meta_path = os.path.join(path, CALLABLE_WEIGHTS), os.path.join(path, "meta.json")
    digest = _listed_sha(meta, CALLABLE_WEIGHTS, meta_path)
    if digest is None:
        if os.path.lexists(file):
            raise ValueError(f"{meta_path!r} lists no SHA-256 of {CALLABLE_WEIGHTS} "
                             "(saved.files): the weights cannot be told from another run's")
        return None, None
    return read_checked(file, MAX_POLICY_FILE_BYTES, digest, meta_path), digest


def _policy_kwargs(meta: dict) -> dict:
    kw = meta.get("policy_kwargs") or {}
    if not isinstance(kw, dict) or not all(isinstance(k, str) and k.isidentifier()
                                           for k in kw):
        raise ValueError(f"meta.json policy_kwargs={shown(kw)}: must be a JSON object of "
                         "keyword arguments")
    return kw


def callable_identity(path: str, meta: dict, resolved: ResolvedCallable) -> str:
    """The SHA-256 that identifies a callable run: its callable's name and module file, its
    weights and policy_kwargs (what its evaluation depends on)."""
    _, weights = _callable_weights(path, meta)
    body = {"callable": resolved.name, "module_sha256": resolved.module_sha256,
            "weights_sha256": weights, "policy_kwargs": _policy_kwargs(meta)}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def load_callable(path: str, meta: dict, resolved: ResolvedCallable, observation_space,
                  action_space, batch: int):
    """(act, reset) of a callable run for ``batch`` environments: the factory called once
    per environment (each episode its own policy, so one that keeps state keeps its own),
    ``act(obs (B, n_obs)) -> actions (B, n)`` clipped to [-1, 1]; an action of another shape
    or not finite, or an error inside the callable, is a ValueError naming it."""
    data, _ = _callable_weights(path, meta)
    weights = {} if data is None else read_weights(data, os.path.join(path, CALLABLE_WEIGHTS))
    kw = _policy_kwargs(meta)
    name = resolved.name
    n_act = int(np.prod(action_space.shape))

    def fail(exc: BaseException) -> ValueError:
        first = str(exc).splitlines()[0] if str(exc) else ""
        return ValueError(f"callable {name}: {type(exc).__name__}: {first[:MAX_SHOWN_CHARS]}")

    # the callable's own errors, SystemExit among them (a granted module calling sys.exit
    # would otherwise end the leaderboard with no table), are refusals of its run; an
    # interruption by the user is not caught
    try:
        mod = importlib.import_module(resolved.module)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # an installed module that does not import
        raise fail(exc) from None
    file = getattr(mod, "__file__", None)
    if not file or os.path.realpath(file) != os.path.realpath(resolved.origin):
        raise ValueError(f"callable {name}: module {resolved.module!r} was imported from "
                         f"{file!r}, not {resolved.origin!r} where it was located: refused")
    fn = getattr(mod, resolved.function, None)
    if not callable(fn):
        raise ValueError(f"callable {name}: module {resolved.module!r} has no function "
                         f"{resolved.function!r}")
    try:
        policies = [fn(weights, observation_space, action_space, **kw) for _ in range(batch)]
    except KeyboardInterrupt:
        raise
    except BaseException as exc:
        raise fail(exc) from None
    if not all(callable(p) for p in policies):
        raise ValueError(f"callable {name}: returned {type(policies[0]).__name__}, not a "
                         "policy(obs) -> action")

    def act(obs: np.ndarray) -> np.ndarray:
        while len(policies) < len(obs):  # a larger batch than announced: one policy each
            try:
                policies.append(fn(weights, observation_space, action_space, **kw))
            except KeyboardInterrupt:
                raise
            except BaseException as exc:
                raise fail(exc) from None
        out = np.empty((len(obs), n_act))
        for k, p in enumerate(policies[:len(obs)]):
            try:
                a = np.asarray(p(obs[k]), dtype=np.float64)
            except KeyboardInterrupt:
                raise
            except BaseException as exc:
                raise fail(exc) from None
            if a.shape not in ((n_act,), (1, n_act)) or not np.isfinite(a).all():
                raise ValueError(f"callable {name}: an action of shape {a.shape} "
                                 f"{'' if np.isfinite(a).all() else '(not finite) '}"
                                 f"where ({n_act},) finite numbers were due")
            out[k] = a.reshape(n_act)
        return np.clip(out, -1.0, 1.0)

    def reset() -> None:
        for p in policies:
            if callable(getattr(p, "reset", None)):
                try:
                    p.reset()
                except KeyboardInterrupt:
                    raise
                except BaseException as exc:
                    raise fail(exc) from None

    return act, reset


_ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0), "identity": lambda x: x}
_LAYER = re.compile(r"(.*?)(\d+)\.(weight|bias)")


def mlp_policy(weights: dict, observation_space, action_space, activation: str = "tanh",
               output: str = "tanh"):
    """A plain MLP policy from its weights (the project's callable, ``BUILTIN_CALLABLES``):
    the layers are the arrays named ``PREFIX<i>.weight`` (out x in, as ``torch.nn.Linear``)
    and ``PREFIX<i>.bias`` in the order of i (a ``torch.nn.Sequential``'s state dict as
    arrays: ``np.savez(path, **{k: v.numpy() for k, v in net.state_dict().items()})``),
    ``activation`` ("tanh", "relu" or "identity") between them, ``output`` "tanh" (squashed
    into [-1, 1]) or "clip" on the last; with arrays ``obs_mean`` and ``obs_var`` the
    observation is normalized first as VecNormalize does ((obs - mean) / sqrt(var + 1e-8),
    clipped to +-10). Returns ``policy(obs (n_obs,)) -> action (n,)``."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation={activation!r}: must be one of {', '.join(_ACTIVATIONS)}")
    if output not in ("tanh", "clip"):
        raise ValueError(f"output={output!r}: must be tanh or clip")
    layers: dict = {}
    for key, a in weights.items():
        m = _LAYER.fullmatch(key)
        if m:
            layers.setdefault(int(m.group(2)), {})[m.group(3)] = np.asarray(a, np.float64)
        elif key not in ("obs_mean", "obs_var"):
            raise ValueError(f"weights: array {key!r}: not a layer (PREFIX<i>.weight, "
                             "PREFIX<i>.bias) nor obs_mean / obs_var")
    n_obs = int(np.prod(observation_space.shape))
    n_act = int(np.prod(action_space.shape))
    chain, width = [], n_obs
    for i in sorted(layers):
        W, b = layers[i].get("weight"), layers[i].get("bias")
        if W is None or W.ndim != 2 or W.shape[1] != width or \
                (b is not None and b.shape != (W.shape[0],)):
            raise ValueError(f"weights: layer {i}: a weight of shape "
                             f"{None if W is None else W.shape} (and a bias of its rows) "
                             f"taking {width} inputs was due")
        chain.append((W, np.zeros(W.shape[0]) if b is None else b))
        width = W.shape[0]
    if not chain or width != n_act:
        raise ValueError(f"weights: {len(chain)} layers ending in {width} outputs; the "
                         f"environment takes {n_act} actions")
    mean, var = weights.get("obs_mean"), weights.get("obs_var")
    if (mean is None) != (var is None) or (mean is not None and (
            np.shape(mean) != (n_obs,) or np.shape(var) != (n_obs,) or np.min(var) < 0)):
        raise ValueError(f"weights: obs_mean and obs_var must both be given, {n_obs} numbers "
                         "each (variances >= 0)")
    act_fn = _ACTIVATIONS[activation]

    def policy(obs):
        x = np.asarray(obs, dtype=np.float64).reshape(n_obs)
        if mean is not None:
            x = np.clip((x - mean) / np.sqrt(var + OBS_EPS), -OBS_CLIP, OBS_CLIP)
        for k, (W, b) in enumerate(chain):
            x = W @ x + b
            if k < len(chain) - 1:
                x = act_fn(x)
        return np.tanh(x) if output == "tanh" else np.clip(x, -1.0, 1.0)

    return policy


# -- writing a submission -------------------------------------------------------------------
def _identity_statistics(observation_space) -> dict:
    """The statistics record (``policy_files.STATS_FORMAT``) of a model trained without
    observation normalization."""
    from .policy_files import STATS_FORMAT

    return {"format": STATS_FORMAT, "norm_obs": False, "norm_reward": False, "clip_obs": 10.0,
            "clip_reward": 10.0, "epsilon": 1e-8, "gamma": 0.99,
            "obs_shape": [int(n) for n in observation_space.shape], "obs_mean": None,
            "obs_var": None, "obs_count": None, "return_mean": None, "return_var": None,
            "return_count": None}


def _common_meta(env_id: str, env_kwargs: dict | None, seed: int, steps_done: int,
                 wall_s: float | None) -> dict:
    from .evaluators import check_env_id, check_seed

    check_env_id(env_id)
    check_seed(seed)
    if isinstance(steps_done, bool) or not isinstance(steps_done, int) or steps_done < 0:
        raise ValueError(f"steps_done={steps_done!r}: must be an integer >= 0 (the steps of "
                         "interaction the training took)")
    meta = {"env_id": env_id, "env_kwargs": dict(env_kwargs or {}), "seed": int(seed),
            "steps_done": int(steps_done), "steps": int(steps_done)}
    if wall_s is not None:
        meta["wall_s"] = float(wall_s)
    return meta


def save_sb3_run(model, out: str, env_id: str, env_kwargs: dict | None = None, venv=None,
                 hyperparams: dict | None = None, wall_s: float | None = None) -> dict:
    """Write the run folder ``out`` of a stable-baselines3 or sb3-contrib model trained by any
    code, as the leaderboard reads it: ``model.zip`` (``model.save``), ``vecnormalize.json``
    (the statistics of ``venv``, a ``VecNormalize``; without one, a record of no
    normalization) and ``meta.json`` (the algorithm, ``env_id``/``env_kwargs`` of the task,
    the model's seed, its ``num_timesteps`` as ``steps_done``, ``hyperparams``, ``wall_s``
    (seconds) and the SHA-256 of both files). The model must have been made with a seed
    (``seed=``: a run is on the table by its seed). Returns the meta.json written."""
    if not isinstance(getattr(model, "seed", None), int):
        raise ValueError("model: made without a seed (seed=...): a run is on the table by "
                         "its seed")
    meta = {"algo": type(model).__name__.lower(),
            **_common_meta(env_id, env_kwargs, model.seed, int(model.num_timesteps), wall_s)}
    aliases = {cls: alias for alias, cls in getattr(model, "policy_aliases", {}).items()}
    meta["hyperparams"] = {"policy": aliases.get(type(model.policy), "MlpPolicy"),
                           **(hyperparams or {})}
    os.makedirs(out, exist_ok=True)
    replace_atomic(os.path.join(out, "model.zip"), lambda tmp: model.save(tmp), suffix=".zip")
    stats = os.path.join(out, "vecnormalize.json")
    if venv is not None and hasattr(venv, "obs_rms"):
        write_statistics(venv, stats)
    else:
        write_json_atomic(stats, _identity_statistics(model.observation_space))
    meta["saved"] = {"files": {n: sha256_file(os.path.join(out, n))
                               for n in ("model.zip", "vecnormalize.json")}}
    write_json_atomic(os.path.join(out, "meta.json"), meta, allow_nan=False)
    return meta


def save_callable_run(out: str, callable_name: str, env_id: str, seed: int, steps_done: int,
                      env_kwargs: dict | None = None, weights: dict | None = None,
                      algo: str = "callable", policy_kwargs: dict | None = None,
                      hyperparams: dict | None = None, backward_passes: int | None = None,
                      wall_s: float | None = None) -> dict:
    """Write the run folder ``out`` of a plain callable policy: ``weights.npz`` (the arrays
    of ``weights``, none without them) and ``meta.json`` (backend ``callable``, the
    ``callable_name`` ``module:function`` the leaderboard calls, ``algo`` (the agent's name
    on the table), ``policy_kwargs``, the task, ``seed``, ``steps_done`` (every simulated
    environment step of the training), ``backward_passes`` (through the simulator, if any),
    ``wall_s`` (seconds) and the SHA-256 of the weights). Returns the meta.json written."""
    if not isinstance(callable_name, str) or not _CALLABLE_NAME.fullmatch(callable_name):
        raise ValueError(f"callable_name={callable_name!r}: must be package.module:function")
    check_algo_name(algo)
    meta = {"backend": "callable", "algo": algo, "callable": callable_name,
            "policy_kwargs": dict(policy_kwargs or {}), "hyperparams": dict(hyperparams or {}),
            **_common_meta(env_id, env_kwargs, seed, steps_done, wall_s)}
    if backward_passes is not None:
        if isinstance(backward_passes, bool) or not isinstance(backward_passes, int) or \
                backward_passes < 0:
            raise ValueError(f"backward_passes={backward_passes!r}: must be an integer >= 0")
        meta["backward_passes"] = int(backward_passes)
    os.makedirs(out, exist_ok=True)
    if weights:
        arrays = {k: np.asarray(v) for k, v in weights.items()}
        replace_atomic(os.path.join(out, CALLABLE_WEIGHTS),
                       lambda tmp: np.savez(tmp, **arrays), suffix=".npz")
        meta["saved"] = {"files": {CALLABLE_WEIGHTS: sha256_file(os.path.join(
            out, CALLABLE_WEIGHTS))}}
    write_json_atomic(os.path.join(out, "meta.json"), meta, allow_nan=False)
    return meta
