"""A trained stable-baselines3 policy loaded from a run folder as data only: nothing in the
folder is unpickled, so a folder from someone else (a leaderboard submission, a download) can
be evaluated without running its code.

What is read, and how (the threat model of docs/reliability.md, "Untrusted folders"):

- ``model.zip``: opened here, not by SB3's ``load``. Its ``data`` entry is read as JSON and
  its ``":serialized:"`` entries (cloudpickled objects: the policy class, the spaces, the
  schedules) are never decoded; the policy is built from its algorithm's policy class
  (``algorithm_class``: any algorithm class of stable-baselines3 or, where it is installed,
  sb3-contrib, by the name meta.json's ``algo`` records; the policy name of meta.json), the
  spaces of the environment the
  evaluation makes and the JSON ``policy_kwargs`` (only the keys of ``POLICY_KWARGS``), and
  its weights are ``policy.pth`` read by ``torch.load(weights_only=True)`` (tensors only)
  into it with ``load_state_dict(strict=True)``.
- the observation normalization: ``vecnormalize.json`` (``STATS_FORMAT``: mean, variance,
  count, clip, epsilon), which training writes beside every ``vecnormalize.pkl``
  (``statistics_path``, ``write_statistics``); the pickle is kept only for SB3's own resume.
- every file (``read_checked``) must be a regular file (not a symbolic link, device or FIFO)
  below a size limit (``MAX_POLICY_FILE_BYTES``, ``MAX_STATS_FILE_BYTES``,
  ``MAX_RECORD_BYTES``), and a model and its statistics must have the SHA-256 that the run's
  own record lists (``sb3_run_files``): meta.json ``saved.files`` for the final save, the
  save record ``NAME.json`` beside ``checkpoints/ALGO_N_steps.zip`` and
  ``best/best_model.zip``. A mismatch is another run's file, or one truncated or replaced.

Every refusal is a ValueError of one line that names the file.
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import json
import math
import os
import re
import zipfile

import numpy as np

from solvers.io import read_regular_file, write_json_atomic

__all__ = ["ACTING_ENTRIES", "MAX_NET_WIDTH", "MAX_NPZ_ARRAYS", "MAX_POLICY_FILE_BYTES",
           "MAX_RECORD_BYTES", "MAX_SHOWN_CHARS", "MAX_STATS_FILE_BYTES", "NPZ_KINDS",
           "ObsNormalizer", "POLICY_KWARGS", "SB3RunFiles", "SB3_ALGORITHMS",
           "SB3_CONTRIB_ALGORITHMS", "STATS_FORMAT", "acting_archive",
           "algorithm_class", "finite_number", "load_policy", "load_run_policy",
           "read_checked", "read_json_checked", "read_npz", "read_statistics",
           "save_record_path", "sb3_algorithms", "sb3_run_files", "shown",
           "statistics_path", "statistics_record", "vec_normalize", "write_statistics"]

# the largest file read whole into memory: a model archive (the largest shipped, SAC with
# 256x256 actor and critics, is 3.5 MB; a policy that needs more is not a pump controller)
MAX_POLICY_FILE_BYTES = 128 * 2**20
MAX_STATS_FILE_BYTES = 4 * 2**20  # vecnormalize.json (39 observations: 2 kB)
MAX_RECORD_BYTES = 4 * 2**20  # meta.json, a save record, model.zip's data entry (26 kB)
MAX_NET_WIDTH = 1 << 16  # a layer of net_arch wider than this is refused before it is built
STATS_FORMAT = "micropump-vecnormalize-v1"
# what ``acting_archive`` keeps of a model archive, and the key prefix of an actor-critic
# policy's actor (stable-baselines3's off-policy policies); its entries' fixed date
ACTING_ENTRIES = ("data", "policy.pth", "_stable_baselines3_version", "system_info.txt")
ACTOR_PREFIX = "actor."
FIXED_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
# stable-baselines3's algorithms and sb3-contrib's (an optional package), by the name
# meta.json records (the class name in lower case); ``sb3_algorithms()`` lists the installed
# ones, read from the packages themselves
SB3_ALGORITHMS = ("a2c", "ddpg", "dqn", "ppo", "sac", "td3")
SB3_CONTRIB_ALGORITHMS = ("ars", "crossq", "maskableppo", "qrdqn", "recurrentppo", "tqc",
                          "trpo")
# the policy_kwargs (of model.zip's data, JSON) a policy is built with; others are refused:
# a JSON value of any other key (an extractor or optimizer class given as a string, a count
# of networks) would be a way to make construction allocate or run what the file says
POLICY_KWARGS = {"net_arch": "list", "log_std_init": "number", "use_sde": "bool",
                 "ortho_init": "bool", "full_std": "bool", "use_expln": "bool",
                 "squash_output": "bool", "share_features_extractor": "bool",
                 "normalize_images": "bool", "clip_mean": "number", "n_critics": "count",
                 "optimizer_kwargs": "numbers",
                 # sb3-contrib: TQC and QR-DQN's quantiles, CrossQ's batch normalization,
                 # ARS's linear policy, RecurrentPPO's LSTM
                 "n_quantiles": "quantiles", "batch_norm": "bool",
                 "batch_norm_momentum": "number", "batch_norm_eps": "number",
                 "renorm_warmup_steps": "steps", "with_bias": "bool",
                 "lstm_hidden_size": "width", "n_lstm_layers": "layers", "shared_lstm": "bool",
                 "enable_critic_lstm": "bool"}
MAX_CRITICS = 8
MAX_QUANTILES = 1024  # TQC's default is 25 a critic, QR-DQN's 200
MAX_LSTM_LAYERS = 8
MAX_WARMUP_STEPS = 10**9
MAX_NPZ_ARRAYS = 4096  # members of an .npz archive read as data (an MLP has two a layer)
# what a dtype kind string of ``read_npz`` reads as, in its refusals
NPZ_KINDS = {"biuf": "numeric arrays", "iuf": "real numbers"}
# a value from a handed-in file shown in a refusal: at most this many characters (a policy
# config of 3,000 layers made a line of 18 kB)
MAX_SHOWN_CHARS = 200


# -- files ----------------------------------------------------------------------------------
def read_checked(path: str, limit: int, sha256: str | None = None,
                 record: str | None = None, root: str | None = None) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes, with ``root`` (a run
    folder) reached from it through no symbolic link and, with ``sha256``, the one ``record``
    lists (``solvers.io.read_regular_file``)."""
    return read_regular_file(path, limit, sha256, record, root=root)


def finite_number(v) -> float | None:
    """``v`` as a float where it is a finite JSON number (an int or a float, not a bool),
    else None: an integer too large for a float (JSON allows 10**400) is not one."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        x = float(v)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def shown(value, limit: int = MAX_SHOWN_CHARS) -> str:
    """``repr(value)`` cut to ``limit`` characters (with the length it had): a value from a
    handed-in file in a refusal, which stays one readable line however large the value."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def read_npz(data: bytes, path: str, kinds: str, limit: int = MAX_POLICY_FILE_BYTES,
             max_arrays: int = MAX_NPZ_ARRAYS) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` archive (its bytes ``data``, checked by ``read_checked``),
    read as data: at most ``max_arrays`` members, each a ``.npy`` of at most ``limit`` bytes
    uncompressed whose header (``numpy.lib.format``, versions 1 and 2) is read first: a dtype
    of a kind in ``kinds`` (``numpy.dtype.kind``: "biuf" for numbers, "iuf" without bools) and
    no objects, and a shape whose elements the member's bytes hold. numpy allocates an array
    by its header's shape, so a member of a few bytes claiming 10**13 elements is refused here
    before anything is allocated. Read-only arrays {name without .npy: array}; ValueError of
    one line naming ``path``."""
    from numpy.lib import format as npy

    def refuse(why: str) -> ValueError:
        return ValueError(f"{path!r}: not an npz archive of {NPZ_KINDS.get(kinds, kinds)} "
                          f"({why})")

    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            infos = z.infolist()
            if len(infos) > max_arrays:
                raise refuse(f"{len(infos)} members, over the limit of {max_arrays}")
            if sum(i.file_size for i in infos) > limit:
                raise refuse(f"over {limit} bytes uncompressed")
            for info in infos:
                name = info.filename
                if not name.endswith(".npy") or name[:-4] in out:
                    raise refuse(f"member {shown(name)}: not one .npy array")
                member = _member(z, name, limit, path)
                f = io.BytesIO(member)
                version = npy.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = npy.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran, dtype = npy.read_array_header_2_0(f)
                else:
                    raise refuse(f"array {shown(name[:-4])}: .npy format {version}")
                if dtype.hasobject or dtype.kind not in kinds or dtype.fields is not None:
                    raise refuse(f"array {shown(name[:-4])} of dtype {dtype}")
                need = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
                held = len(member) - f.tell()
                if need > held:
                    raise refuse(f"array {shown(name[:-4])}: its header claims shape "
                                 f"{shown(shape)} ({need} bytes), the member holds {held}")
                f.seek(0)  # read_array reads the header again
                a = npy.read_array(f, allow_pickle=False)
                a.flags.writeable = False  # the B policies of an evaluation share them
                out[name[:-4]] = a
    except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError, RuntimeError) as exc:
        raise refuse(f"{type(exc).__name__}: "
                     f"{str(exc).splitlines()[0][:MAX_SHOWN_CHARS] if str(exc) else ''}"
                     ) from None
    except ValueError as exc:
        if str(exc).startswith(repr(path)):
            raise
        raise refuse(f"ValueError: {str(exc).splitlines()[0][:MAX_SHOWN_CHARS]}") from None
    return out


def _loads(data: bytes, path: str):
    def no_constant(name: str):  # NaN and Infinity are not JSON
        raise ValueError(f"{name} is not a JSON number")

    try:
        return json.loads(data.decode("utf-8"), parse_constant=no_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ValueError(f"{path!r}: unreadable ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


def read_json_checked(path: str, limit: int = MAX_RECORD_BYTES):
    """The JSON document of ``path`` (meta.json, a save record), read by ``read_checked``."""
    return _loads(read_checked(path, limit), path)


def save_record_path(model_zip: str) -> str:
    """The record of a save (``ALGO_N_steps.json`` beside ``ALGO_N_steps.zip``,
    ``best/best_model.json``): its run id, steps and the SHA-256 of every file, written
    after them."""
    return model_zip[:-len(".zip")] + ".json"


def statistics_path(pickle_path: str) -> str:
    """The data-format statistics beside SB3's pickled ``VecNormalize``: ``vecnormalize.pkl``
    -> ``vecnormalize.json``, ``ALGO_vecnormalize_N_steps.pkl`` -> ``..._steps.json``."""
    root, _ = os.path.splitext(pickle_path)
    return root + ".json"


# -- normalization statistics ---------------------------------------------------------------
def _finite_list(a) -> list:
    # JSON has no NaN: a value that is not finite is written as null (and refused on reading)
    return [float(v) if math.isfinite(v) else None for v in np.asarray(a, float).ravel()]


def statistics_record(venv) -> dict:
    """The observation (and return) statistics of a stable-baselines3 ``VecNormalize`` as
    JSON data (``STATS_FORMAT``); ``vars`` because an unpickled one without its environment
    answers a missing attribute by recursing into it."""
    d = vars(venv)
    rms, ret = d.get("obs_rms"), d.get("ret_rms")
    if isinstance(rms, dict):
        raise ValueError("normalization statistics of a dict observation space: not "
                         "supported as data")
    space = d.get("observation_space")
    shape = list(rms.mean.shape if rms is not None else getattr(space, "shape", ()) or ())
    return {
        "format": STATS_FORMAT, "norm_obs": bool(d["norm_obs"]),
        "norm_reward": bool(d["norm_reward"]), "clip_obs": float(d["clip_obs"]),
        "clip_reward": float(d["clip_reward"]), "epsilon": float(d["epsilon"]),
        "gamma": float(d["gamma"]), "obs_shape": [int(n) for n in shape],
        "obs_mean": None if rms is None else _finite_list(rms.mean),
        "obs_var": None if rms is None else _finite_list(rms.var),
        "obs_count": None if rms is None else float(rms.count),
        "return_mean": None if ret is None else _finite_list(ret.mean)[0],
        "return_var": None if ret is None else _finite_list(ret.var)[0],
        "return_count": None if ret is None else float(ret.count)}


def write_statistics(venv, path: str) -> None:
    """Write ``statistics_record(venv)`` to ``path`` atomically."""
    write_json_atomic(path, statistics_record(venv), allow_nan=False)


def _number(v, path: str, key: str, positive: bool = False) -> float:
    if finite_number(v) is None or (positive and v <= 0):
        raise ValueError(f"{path!r}: {key}={v!r}: must be a finite"
                         f"{' positive' if positive else ''} number")
    return float(v)


def read_statistics(data: bytes, path: str, obs_shape: tuple) -> dict:
    """The statistics of a ``vecnormalize.json`` (its bytes ``data``, already checked),
    validated against the environment's observation shape ``obs_shape``: {"norm_obs",
    "clip_obs", "epsilon", "gamma", "clip_reward", "mean", "var", "count"} (arrays of
    ``obs_shape``; None without observation normalization)."""
    s = _loads(data, path)
    if not isinstance(s, dict) or s.get("format") != STATS_FORMAT:
        raise ValueError(f"{path!r}: not normalization statistics of format {STATS_FORMAT}")
    if not isinstance(s.get("norm_obs"), bool):
        raise ValueError(f"{path!r}: norm_obs={s.get('norm_obs')!r}: must be true or false")
    out = {"norm_obs": s["norm_obs"],
           "clip_obs": _number(s.get("clip_obs"), path, "clip_obs", True),
           "clip_reward": _number(s.get("clip_reward"), path, "clip_reward", True),
           "epsilon": _number(s.get("epsilon"), path, "epsilon", True),
           "gamma": _number(s.get("gamma"), path, "gamma"),
           "mean": None, "var": None, "count": None}
    theirs = s.get("obs_shape")
    if not isinstance(theirs, list) or not all(isinstance(n, int) and not isinstance(n, bool)
                                               and n >= 0 for n in theirs):
        raise ValueError(f"{path!r}: obs_shape={theirs!r}: must be a list of sizes")
    if tuple(theirs) != tuple(obs_shape):
        raise ValueError(f"{path!r}: normalization statistics of observations of shape "
                         f"{tuple(theirs)}, but the environment's are {tuple(obs_shape)} "
                         "(another environment?)")
    if not s["norm_obs"]:
        return out
    n = int(np.prod(obs_shape))
    for key in ("obs_mean", "obs_var"):
        v = s.get(key)
        if not isinstance(v, list) or len(v) != n:
            raise ValueError(f"{path!r}: {key} must be a list of {n} numbers")
        for x in v:
            _number(x, path, key + " entry")
    out["mean"] = np.asarray(s["obs_mean"], dtype=np.float64).reshape(obs_shape)
    out["var"] = np.asarray(s["obs_var"], dtype=np.float64).reshape(obs_shape)
    if (out["var"] < 0).any():
        raise ValueError(f"{path!r}: obs_var holds a negative variance")
    out["count"] = _number(s.get("obs_count"), path, "obs_count", True)
    return out


class ObsNormalizer:
    """``VecNormalize.normalize_obs`` of stable-baselines3 from ``read_statistics``: the same
    operations in the same precision (float64 statistics, the result cast to float32), so a
    policy sees the observations it saw in its evaluations during training."""

    def __init__(self, stats: dict) -> None:
        self.stats = stats

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        s = self.stats
        if not s["norm_obs"]:
            return np.array(obs, copy=True)
        return np.clip((obs - s["mean"]) / np.sqrt(s["var"] + s["epsilon"]), -s["clip_obs"],
                       s["clip_obs"]).astype(np.float32)


def vec_normalize(venv, stats: dict):
    """A stable-baselines3 ``VecNormalize`` around ``venv`` holding ``stats``
    (``read_statistics``), for evaluation: not training, rewards not normalized."""
    from stable_baselines3.common.vec_env import VecNormalize

    out = VecNormalize(venv, training=False, norm_obs=stats["norm_obs"], norm_reward=False,
                       clip_obs=stats["clip_obs"], clip_reward=stats["clip_reward"],
                       gamma=stats["gamma"], epsilon=stats["epsilon"])
    if stats["norm_obs"]:
        out.obs_rms.mean = stats["mean"].copy()
        out.obs_rms.var = stats["var"].copy()
        out.obs_rms.count = stats["count"]
    return out


# -- the policy -----------------------------------------------------------------------------
def _algorithm_classes(package: str) -> dict:
    """{name in lower case: class} of the algorithms a package exports (its ``__all__``
    names that are ``BaseAlgorithm`` subclasses); {} where it is not installed."""
    import importlib
    import importlib.util

    if importlib.util.find_spec(package) is None:
        return {}
    from stable_baselines3.common.base_class import BaseAlgorithm

    mod = importlib.import_module(package)
    out = {}
    for attr in getattr(mod, "__all__", ()):
        cls = getattr(mod, attr, None)
        if inspect.isclass(cls) and issubclass(cls, BaseAlgorithm):
            out[attr.lower()] = cls
    return out


def sb3_algorithms() -> dict:
    """{package: names}: the algorithms ``algorithm_class`` finds, per installed package
    (``stable_baselines3``, and ``sb3_contrib`` where it is installed)."""
    return {p: tuple(sorted(c)) for p in ("stable_baselines3", "sb3_contrib")
            if (c := _algorithm_classes(p))}


def algorithm_class(name: str):
    """The algorithm class of meta.json's ``algo``: the class of that name (in any case:
    ``td3``, ``TQC``) that stable-baselines3 or, where it is installed, sb3-contrib exports.
    Only those packages' algorithm classes are found: a name is never imported as a module.
    ValueError naming the algorithms there are, and saying when sb3-contrib, which holds the
    one asked for, is not installed."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"algorithm {name!r}: must be the name of a stable-baselines3 or "
                         "sb3-contrib algorithm")
    key = name.lower()
    for package in ("stable_baselines3", "sb3_contrib"):
        cls = _algorithm_classes(package).get(key)
        if cls is not None:
            return cls
    found = sb3_algorithms()
    if key in SB3_CONTRIB_ALGORITHMS and "sb3_contrib" not in found:
        raise ValueError(f"algorithm {name!r}: an algorithm of sb3-contrib, which is not "
                         "installed (pip install sb3-contrib)")
    listed = "; ".join(f"{p}: {', '.join(n)}" for p, n in found.items())
    missing = "" if "sb3_contrib" in found else " (sb3-contrib is not installed)"
    raise ValueError(f"algorithm {name!r}: not an algorithm class of stable-baselines3 or "
                     f"sb3-contrib ({listed}){missing}")


def _member(z: zipfile.ZipFile, name: str, limit: int, path: str) -> bytes:
    try:
        info = z.getinfo(name)
    except KeyError:
        raise ValueError(f"{path!r}: not a readable model archive (no {name!r} in it: "
                         "not a stable-baselines3 model, or truncated)") from None
    if info.file_size > limit:  # the declared size; the read below is bounded too
        raise ValueError(f"{path!r}: {name} of {info.file_size} bytes, over the limit of "
                         f"{limit}: refused")
    with z.open(info) as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise ValueError(f"{path!r}: {name} over the limit of {limit} bytes: refused")
    return data


def _widths(arch, path: str) -> list[list[int]]:
    """The layer lists of a JSON ``net_arch`` (a list, or a dict of lists such as
    {"pi": [...], "vf": [...]})."""
    lists = list(arch.values()) if isinstance(arch, dict) else [arch]
    for L in lists:
        if not isinstance(L, list) or not all(isinstance(w, int) and not isinstance(w, bool)
                                              and 0 < w <= MAX_NET_WIDTH for w in L):
            raise ValueError(f"{path!r}: policy_kwargs net_arch={shown(arch)}: must be a list of "
                             f"layer widths (1 to {MAX_NET_WIDTH}) or a dict of such lists")
    return lists


def _kwarg_ok(kind: str | None, v, path: str) -> bool:
    """Whether ``v`` is a value of the ``POLICY_KWARGS`` kind ``kind`` (None: not a key that
    is loaded)."""
    if kind == "list":
        _widths(v, path)  # refuses a bad one with its own message
        return True
    if kind == "number":
        return finite_number(v) is not None
    if kind == "bool":
        return isinstance(v, bool)
    if kind == "count":
        return isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_CRITICS
    if kind == "numbers":
        return isinstance(v, dict) and all(
            finite_number(x) is not None for x in v.values())
    bounds = {"quantiles": MAX_QUANTILES, "width": MAX_NET_WIDTH, "layers": MAX_LSTM_LAYERS,
              "steps": MAX_WARMUP_STEPS}
    if kind in bounds:
        low = 0 if kind == "steps" else 1
        return isinstance(v, int) and not isinstance(v, bool) and low <= v <= bounds[kind]
    return False


def _activation_classes() -> dict:
    """{the text SB3 writes for the class (``str(cls)``): the class} of the activations a
    policy may be built with (a fixed table: a name in a file is never imported)."""
    from torch import nn

    return {str(c): c for c in (nn.Tanh, nn.ReLU, nn.LeakyReLU, nn.ELU, nn.SELU, nn.GELU,
                                nn.SiLU, nn.Sigmoid, nn.Softplus, nn.Identity)}


def _policy_kwargs(data: dict, policy_cls, path: str) -> dict:
    kw = data.get("policy_kwargs", {})
    if kw is None:
        kw = {}
    classes: dict = {}
    if isinstance(kw, dict) and ":serialized:" in kw:
        # a class among them (an activation, A2C's RMSprop optimizer): SB3 pickles the whole
        # dict and writes a readable copy beside it (JSON values as they are, a class as its
        # str); the copy is read, the pickle never
        if kw.get(":type:") != str(dict):
            raise ValueError(f"{path!r}: its policy_kwargs are a pickled object (':serialized:' "
                             "in data), which is not loaded: only JSON policy_kwargs are")
        kw = {k: v for k, v in kw.items() if k not in (":type:", ":serialized:")}
        known = _activation_classes()
        if "activation_fn" in kw:
            fn = kw["activation_fn"]
            if not isinstance(fn, str) or fn not in known:  # (a list is not hashable)
                raise ValueError(f"{path!r}: policy_kwargs activation_fn={shown(fn)}"
                                 f": not one of the activations built from data ("
                                 f"{', '.join(c.__name__ for c in known.values())})")
            classes["activation_fn"] = known[kw.pop("activation_fn")]
        opt = kw.get("optimizer_class")
        if opt is not None and not (isinstance(opt, str) and
                                    opt.startswith("<class 'torch.optim.")):
            raise ValueError(f"{path!r}: policy_kwargs optimizer_class={opt!r}: not a torch "
                             "optimizer")
        if opt is not None:  # the optimizer is not used to act: built with the default
            kw.pop("optimizer_class")
            kw.pop("optimizer_kwargs", None)
    if not isinstance(kw, dict):
        raise ValueError(f"{path!r}: policy_kwargs in data must be a JSON object")
    kw = dict(kw)
    for key, v in kw.items():
        if not _kwarg_ok(POLICY_KWARGS.get(key), v, path):
            raise ValueError(f"{path!r}: policy_kwargs {key[:MAX_SHOWN_CHARS]}={shown(v)}: not "
                             f"loaded as data (the keys loaded: "
                             f"{', '.join(sorted(POLICY_KWARGS))})")
    params = inspect.signature(policy_cls.__init__).parameters
    # the on-policy algorithms pass use_sde beside policy_kwargs (SAC puts it inside)
    if "use_sde" in params and "use_sde" not in kw and isinstance(data.get("use_sde"), bool):
        kw["use_sde"] = data["use_sde"]
    return {**kw, **classes}


def _constant(_progress: float) -> float:
    return 0.0  # the learning rate of a policy that is only evaluated


def load_policy(archive: bytes, path: str, algo: str, observation_space, action_space,
                policy: str | None = "MlpPolicy"):
    """The policy (a stable-baselines3 ``BasePolicy``, in evaluation mode, on the CPU) of the
    model archive ``archive`` (the bytes of ``path``, checked by ``read_checked``), trained
    by ``algo`` (``algorithm_class``: stable-baselines3's or sb3-contrib's) with the policy
    ``policy`` of that algorithm (None: ``MlpPolicy``, or the algorithm's first where it has
    none), for an environment of ``observation_space`` and ``action_space``. Nothing is
    unpickled: see the module's docstring. ``policy.predict(obs, state, episode_start,
    deterministic=True)`` plays it (``state``: a recurrent policy's, else None)."""
    import torch

    cls = algorithm_class(algo)
    aliases = getattr(cls, "policy_aliases", {})
    if policy is None:  # the algorithm's first policy (MlpPolicy; RecurrentPPO's MlpLstmPolicy)
        policy = "MlpPolicy" if "MlpPolicy" in aliases else next(iter(aliases), "MlpPolicy")
    if policy not in aliases:
        raise ValueError(f"{path!r}: policy {policy!r}: must be one of "
                         f"{', '.join(sorted(aliases))} of {cls.__name__}")
    policy_cls = aliases[policy]
    try:
        with zipfile.ZipFile(io.BytesIO(archive)) as z:
            data = _loads(_member(z, "data", MAX_RECORD_BYTES, path), path + ":data")
            weights = _member(z, "policy.pth", MAX_POLICY_FILE_BYTES, path)
    except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError) as exc:
        raise ValueError(f"{path!r}: not a readable model archive ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path!r}: its data is not a JSON object")
    recorded = data.get("policy_class")
    module = recorded.get("__module__") if isinstance(recorded, dict) else None
    if isinstance(module, str) and module != policy_cls.__module__:
        # SB3 writes the policy class's module as text beside its pickle: a model of another
        # algorithm (a SAC acting archive called TQC) is told by it; not proof, a label check
        raise ValueError(f"{path!r}: its policy is of {shown(module)}, not of "
                         f"{policy_cls.__module__} ({cls.__name__}'s {policy}): not "
                         f"a {algo.upper()} model")
    kw = _policy_kwargs(data, policy_cls, path)
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except Exception as exc:  # the restricted unpickler refuses anything but tensors
        raise ValueError(f"{path!r}: policy.pth is not weights only ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise ValueError(f"{path!r}: policy.pth is not a state dict of tensors")
    for k, v in state.items():  # an expanded view (stride 0) holds few numbers, counts many
        if v.numel() * v.element_size() > v.untyped_storage().nbytes():
            raise ValueError(f"{path!r}: policy.pth tensor {shown(k)} views more numbers than "
                             "it stores (an expanded tensor): not weights")
    # a net_arch that needs more numbers than policy.pth holds cannot be this model: refuse
    # it before building it (a JSON net_arch could ask for gigabytes)
    held = _numbers_stored(state)
    n_obs = int(np.prod(observation_space.shape))
    lists = _widths(kw.get("net_arch", []), path)
    arch = kw.get("net_arch")
    # an acting archive of an actor-critic policy (the classes that make an actor): the
    # actor's weights only
    actor = _actor_state(state) if hasattr(policy_cls, "make_actor") else None
    if actor is not None and isinstance(arch, dict):
        lists = [arch.get("pi", [])]  # the actor's own layers are what the file must hold;
        # the critics, never loaded from it nor used to act, are built smallest, so that
        # their widths (which the file cannot bound) allocate nothing
        kw["net_arch"] = {**arch, "qf": []}
    for L in lists:
        need = sum(a * b for a, b in zip([n_obs, *L], L))
        if need > held:
            raise ValueError(f"{path!r}: policy_kwargs net_arch {shown(kw['net_arch'])} needs "
                             f"{need} weights, but policy.pth holds {held}: not this model")
    if "lstm_hidden_size" in kw:  # an LSTM's four gates, its input and recurrent weights
        h = kw["lstm_hidden_size"]
        need = 4 * h * (n_obs + h) * kw.get("n_lstm_layers", 1)
        if need > held:
            raise ValueError(f"{path!r}: policy_kwargs lstm_hidden_size {h} needs {need} "
                             f"weights, but policy.pth holds {held}: not this model")
    what = f"a {algo.upper()} model"
    # ARS's policies take no learning rate schedule (they are not trained by gradients)
    args = (_constant,) if "lr_schedule" in inspect.signature(policy_cls.__init__).parameters \
        else ()
    try:
        with torch.no_grad():
            pol = policy_cls(observation_space, action_space, *args, **kw)
            if actor is not None:
                # an archive of the acting weights (``acting_archive``): the actor's, all of
                # them; the critics, unused when acting, stay as built
                pol.actor.load_state_dict(actor, strict=True)
            else:
                pol.load_state_dict(state, strict=True)
    except Exception as exc:
        raise ValueError(f"{path!r}: not {what} of this environment ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    pol = pol.to("cpu")
    pol.set_training_mode(False)
    if kw.get("use_sde"):
        pol.reset_noise()  # as SB3's load does (the exploration matrix; unused when deterministic)
    return pol


def _numbers_stored(state: dict) -> int:
    """How many numbers the tensors of ``state`` store: each storage counted once (tensors
    that view one storage hold its numbers once, however many of them there are)."""
    seen: dict = {}
    for v in state.values():
        storage = v.untyped_storage()
        seen.setdefault(storage.data_ptr(), storage.nbytes() // max(v.element_size(), 1))
    return int(sum(seen.values()))


def _actor_state(state: dict) -> dict | None:
    """The actor's weights (without the ``actor.`` prefix) where ``state`` holds those and
    nothing else (an archive of the acting weights of an actor-critic policy: SAC, TD3, DDPG,
    TQC, CrossQ); else None (a whole policy's state dict)."""
    if state and all(k.startswith(ACTOR_PREFIX) for k in state):
        return {k[len(ACTOR_PREFIX):]: v for k, v in state.items()}
    return None


def acting_archive(archive: bytes, path: str) -> tuple[bytes, list[str]]:
    """(an archive of what acting needs of the stable-baselines3 model archive ``archive``,
    the names of the entries left out): ``data`` (the JSON of the policy's construction, the
    seed, ``num_timesteps``), SB3's version and system records, and ``policy.pth``, of an
    actor-critic policy its actor's weights only (``actor.*``: the critics and their targets
    only train). The optimizers' states and the training variables (SAC's entropy
    coefficient) are left out, so the archive evaluates (``load_policy``) but does not resume
    a training, nor load with SB3's own ``load``. Entries are written in the original's order
    with fixed dates: the same archive gives the same bytes. ValueError for an archive that
    is not a stable-baselines3 model."""
    import torch

    try:
        with zipfile.ZipFile(io.BytesIO(archive)) as z:
            infos = z.infolist()
            names = [i.filename for i in infos]
            for need in ("data", "policy.pth"):
                if need not in names:
                    raise ValueError(f"{path!r}: no {need!r} in it: not a stable-baselines3 "
                                     "model archive")
            entries = {i.filename: (i, _member(z, i.filename, MAX_POLICY_FILE_BYTES, path))
                       for i in infos if i.filename in ACTING_ENTRIES}
    except (zipfile.BadZipFile, EOFError, OSError) as exc:
        raise ValueError(f"{path!r}: not a readable model archive ({type(exc).__name__})") \
            from None
    state = torch.load(io.BytesIO(entries["policy.pth"][1]), map_location="cpu",
                       weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"{path!r}: policy.pth is not a state dict of tensors")
    actor = {k: v for k, v in state.items() if k.startswith(ACTOR_PREFIX)}
    if actor and len(actor) < len(state):
        buf = io.BytesIO()
        torch.save(actor, buf)
        entries["policy.pth"] = (entries["policy.pth"][0], buf.getvalue())
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for name in names:
            if name in entries:
                info, data = entries[name]
                fixed = zipfile.ZipInfo(name, date_time=FIXED_ZIP_DATE)
                fixed.compress_type = info.compress_type
                z.writestr(fixed, data)
    return out.getvalue(), [n for n in names if n not in entries]


# -- a run folder ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SB3RunFiles:
    """What ``micropump evaluate`` and the leaderboard load of a run, with the SHA-256 that
    the run's record (``record``, ``stats_record``) lists for each file."""

    model: str
    model_sha256: str
    record: str
    stats: str
    stats_sha256: str
    stats_record: str
    meta_path: str
    meta: dict


_HINT = ("expected a folder written by `micropump train` (model.zip, vecnormalize.json, "
         "meta.json) or a model .zip in it")
_CONVERT = ("a folder from before statistics as data: convert it (your own files only) with "
            "python results/convert_statistics.py FOLDER")


def _listed(record: dict | None, name: str, record_path: str, what: str) -> str:
    files = record.get("files") if isinstance(record, dict) else None
    digest = files.get(name) if isinstance(files, dict) else None
    if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise ValueError(f"{what}: {record_path!r} lists no SHA-256 of {name} (the run's "
                         f"record of its files); {_CONVERT}")
    return digest


def sb3_run_files(model_path: str) -> SB3RunFiles:
    """The files of what ``micropump evaluate`` is given, each with the hash the run recorded:
    a training folder or its ``model.zip`` (meta.json ``saved.files``), a checkpoint
    ``checkpoints/ALGO_N_steps.zip`` (its record ``ALGO_N_steps.json``, its own statistics
    ``ALGO_vecnormalize_N_steps.json``) or ``best/best_model.zip`` (``best/best_model.json``;
    statistics of its own if it lists them, else the training folder's). meta.json is the
    training folder's (beside the model or in the folder above)."""
    if os.path.isdir(model_path):  # (the folder as given: a link to it is the user's own)
        folder, zip_path = model_path, os.path.join(model_path, "model.zip")
    else:
        folder, zip_path = os.path.dirname(model_path) or ".", model_path
    what = f"model {model_path!r}"
    if not os.path.lexists(zip_path):
        raise ValueError(f"{what}: no {zip_path!r}; {_HINT}")
    home = next((d for d in (folder, os.path.dirname(os.path.abspath(folder)))
                 if os.path.lexists(os.path.join(d, "meta.json"))), None)
    if home is None:
        raise ValueError(f"{what}: no meta.json beside it or in the folder above; {_HINT}")
    meta_path = os.path.join(home, "meta.json")
    meta = read_json_checked(meta_path)
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path!r}: not written by `micropump train` (not an object)")
    saved = meta.get("saved")
    name = os.path.basename(zip_path)
    same = os.path.samefile(folder, home)
    if same and name == "model.zip":
        record, record_path = saved, meta_path
    else:
        record_path = save_record_path(zip_path)
        if not os.path.lexists(record_path):
            raise ValueError(f"{what}: no save record {record_path!r} with its SHA-256 "
                             "(best/ and checkpoints/ of runs from before records are not "
                             "loaded: evaluate the run's folder)")
        record = read_json_checked(record_path)
        run_id = meta.get("run_id")
        if run_id is not None and isinstance(record, dict) and record.get("run_id") != run_id:
            raise ValueError(f"{what}: {record_path!r} is of another training (run id "
                             f"{record.get('run_id')!r}, not {run_id!r} of {meta_path!r})")
    model_sha = _listed(record, name, record_path, what)
    m = re.fullmatch(r"(.+)_(\d+)_steps\.zip", name)
    files = record.get("files", {}) if isinstance(record, dict) else {}
    if m and not same:  # a checkpoint: its own statistics, in its own record
        stats_name = f"{m.group(1)}_vecnormalize_{m.group(2)}_steps.json"
        stats, stats_record, srec = os.path.join(folder, stats_name), record_path, record
    elif "vecnormalize.json" in files or same:
        stats_name, stats, stats_record, srec = ("vecnormalize.json",
                                                 os.path.join(folder, "vecnormalize.json"),
                                                 record_path, record)
    else:  # best/ without statistics of its own: the training's
        stats_name, stats, stats_record, srec = ("vecnormalize.json",
                                                 os.path.join(home, "vecnormalize.json"),
                                                 meta_path, saved)
    if not os.path.lexists(stats):
        pkl = stats[:-len(".json")] + ".pkl"
        had = " (its vecnormalize.pkl is a pickle, which is not loaded)" if \
            os.path.lexists(pkl) else ""
        raise ValueError(f"{what}: no {stats_name} (the observation normalization "
                         f"statistics as data) at {stats!r}{had}; {_CONVERT}")
    stats_sha = _listed(srec, stats_name, stats_record, what)
    return SB3RunFiles(zip_path, model_sha, record_path, stats, stats_sha, stats_record,
                       meta_path, meta)


def load_run_policy(files: SB3RunFiles, observation_space, action_space):
    """(policy, statistics) of ``files`` (``sb3_run_files``) for an environment of these
    spaces: each file checked (``read_checked``) against its recorded SHA-256, then loaded as
    data (``load_policy``, ``read_statistics``)."""
    meta = files.meta
    stats = read_statistics(read_checked(files.stats, MAX_STATS_FILE_BYTES, files.stats_sha256,
                                         files.stats_record),
                            files.stats, observation_space.shape)
    archive = read_checked(files.model, MAX_POLICY_FILE_BYTES, files.model_sha256, files.record)
    hp = meta.get("hyperparams") if isinstance(meta.get("hyperparams"), dict) else {}
    name = hp.get("policy")  # None: the algorithm's first (load_policy)
    if name is not None and not isinstance(name, str):
        raise ValueError(f"{files.meta_path!r}: hyperparams policy={name!r}: must be a "
                         "policy name such as MlpPolicy")
    policy = load_policy(archive, files.model, str(meta.get("algo")), observation_space,
                         action_space, name)
    return policy, stats
