"""PPO on Ray RLlib (``micropump train ppo --backend rllib``): training on a local Ray instance
or a running cluster (``address``), each env runner stepping the native batched vector env
(``gym.make_vec``'s vector entry point: one lockstep batch of pumps per runner). Ray is the
distributed engine; this module only maps the project's options onto an ``PPOConfig``,
registers the environments, checkpoints and resumes. Needs the ``ray`` extra.

A training folder holds ``meta.json`` (the run's options and progress), ``progress.jsonl``
(one line per training iteration: env steps, mean episode return, wall time) and
``checkpoint/`` (RLlib's ``save_to_path``; replaced atomically after every iteration), from
which ``resume`` continues and ``micropump evaluate`` plays the policy.

Untrusted folders (``micropump evaluate``, ``micropump leaderboard``: a folder someone sent).
RLlib's checkpoint is a tree of pickles (``class_and_ctor_args.pkl`` names the classes to
build, ``*state.pkl`` their states): unpickling any of them runs whatever code the file
names. ``load_policy`` unpickles none of them: it rebuilds the RL module from JSON (the
env's spaces from the env ``meta.json`` names, the network from its hyperparameters, as
``ppo_config`` builds it for training) and reads only the module's weights,
``.../default_policy/module_state.pkl``, with a reader that knows nothing but plain numeric
numpy arrays in a dict (``read_module_state``: no class or function named by the file is
imported or called). Every file read is first checked: a regular file (not a link, a device
or a pipe) below ``MAX_FILE_BYTES``, whose SHA-256 is the one ``meta.json`` records
(``RECORD_KEY``: every file of the checkpoint, written by each save). ``resume`` (RLlib's
``Algorithm.from_checkpoint``, which unpickles the whole tree) runs only in a folder that a
run marked as an RLlib training (``solvers.io.read_run_marker``) and whose checkpoint is, file
for file, the recorded one (``verify_checkpoint``); that check reads JSON and hashes bytes,
nothing else. The record guards against a damaged, truncated or swapped checkpoint, not
against a forger: who can write the folder can write its meta.json too, which is why
evaluating a folder never unpickles.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import time

import numpy as np

from solvers.io import (
    RUN_MARKER,
    complete_dir,
    exclusive_folder,
    read_regular_file,
    read_run_marker,
    replace_dir_atomic,
    run_folder,
    write_atomic,
    write_json_atomic,
)

from .evaluators import check_env_id, check_env_kwargs, check_seed, current_id

__all__ = ["ADDRESS_TIMEOUT_SECONDS", "BACKENDS", "CHECKPOINT", "DEFAULT_RUNNERS",
           "LOCAL_ADDRESSES", "MANIFEST", "MAX_FILE_BYTES", "MAX_META_BYTES", "MODULE_PATH",
           "MODULE_STATE", "PENDING_KEY", "PROGRESS", "RECORD_KEY", "TENSORBOARD",
           "check_address", "checkpoint_files", "evaluate_rllib", "is_rllib_folder",
           "latest_checkpoint", "load_policy", "make_env", "ppo_config", "read_meta",
           "read_module_state", "register", "resume_rllib", "train_rllib", "verify_checkpoint"]

BACKENDS = ("sb3", "rllib")
DEFAULT_RUNNERS = 0  # env runners besides the driver's own (0: sample in the driver process)
CHECKPOINT = "checkpoint"
PROGRESS = "progress.jsonl"
# what an RLlib training writes into its run folder (solvers.io.run_folder)
TENSORBOARD = "tb"  # TensorBoard logs of the training (rollout/ep_rew_mean, over_baseline)
MANIFEST = ("meta.json", PROGRESS, CHECKPOINT + "/", CHECKPOINT + ".old/", TENSORBOARD + "/")
MODULE_PATH = ("learner_group", "learner", "rl_module", "default_policy")
MODULE_STATE = "module_state.pkl"  # the module's weights in MODULE_PATH (a pickle of arrays)
# meta.json's record of the checkpoint: {path in checkpoint/ ("/"-separated): SHA-256} of
# every file of the latest save; PENDING_KEY the same of a save being put in place (written
# before the swap, so that a stop between the swap and the next meta.json leaves a record
# of whichever checkpoint is there)
RECORD_KEY = "checkpoint_files"
PENDING_KEY = "checkpoint_files_next"
# a checkpoint file above this is refused unread: the 64x64 policies' module state is 31 kB,
# the learner's state with Adam's moments 64 kB; a net of 2048x2048 stays below 100 MB
MAX_FILE_BYTES = 256 * 2**20
MAX_META_BYTES = 16 * 2**20  # meta.json (a few kB: options, progress, the record)
ADDRESS_TIMEOUT_SECONDS = 5.0  # how long a cluster address may take to accept a connection
LOCAL_ADDRESSES = (None, "", "local")  # a new local Ray instance


def make_env(env_config) -> object:
    """RLlib's env creator for every micropump env id (registered under the env id with
    ``ray.tune.registry.register_env``): with ``num_envs`` in the config (RLlib asks so in
    ``vector_entry_point`` mode) the native batched vector env, else one env."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (a fresh Ray worker registers the environments)

    cfg = dict(env_config)
    env_id = cfg.pop("env_id")
    n = cfg.pop("num_envs", None)
    if n is None:
        return gym.make(env_id, **cfg)
    return gym.make_vec(env_id, num_envs=int(n), vectorization_mode="vector_entry_point", **cfg)


def register(env_id: str) -> None:
    """The env id known to RLlib (in this process and, through Ray, its workers)."""
    from ray.tune.registry import register_env

    check_env_id(env_id)
    register_env(env_id, make_env)


def ppo_config(env_id: str, env_kwargs: dict, n_envs: int, seed: int,
               num_env_runners: int = DEFAULT_RUNNERS, hyperparams: dict | None = None,
               steps: int | None = None):
    """An RLlib ``PPOConfig`` for ``env_id``: ``n_envs`` batched pumps per env runner, the zoo
    entry's PPO settings mapped onto RLlib's (n_steps x n_envs x runners: the train batch;
    batch_size: the minibatch; n_epochs, learning_rate, gamma, gae_lambda, clip_range,
    ent_coef; net_arch: fcnet_hiddens; a ``lin_X`` learning rate becomes RLlib's schedule
    from X at step 0 to 0 at ``steps``)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    hp = dict(hyperparams or {})
    kw = dict(hp.get("algo_kwargs", {}))
    n_steps = int(kw.get("n_steps", 64))
    batch = n_steps * n_envs * max(1, num_env_runners)
    lr = kw.get("learning_rate", 3e-4)
    if callable(lr):  # rl_zoo3's lin_X
        lr = [[0, float(lr.initial)], [int(steps or batch), 0.0]]
    clip = kw.get("clip_range", 0.2)
    clip = float(getattr(clip, "initial", clip))
    unknown = sorted(set(kw) - {"n_steps", "batch_size", "n_epochs", "learning_rate", "gamma",
                                "gae_lambda", "clip_range", "ent_coef"})
    if unknown:
        raise ValueError(f"hyperparameters {unknown}: not mapped onto RLlib's PPO (it takes "
                         "n_steps, batch_size, n_epochs, learning_rate, gamma, gae_lambda, "
                         "clip_range, ent_coef)")
    hidden = (hp.get("policy_kwargs") or {}).get("net_arch", [64, 64])
    if not (isinstance(hidden, list) and all(isinstance(h, int) and h > 0 for h in hidden)):
        raise ValueError(f"policy_kwargs net_arch={hidden!r}: RLlib takes a list of layer "
                         "sizes shared by policy and value function")
    training = {"train_batch_size_per_learner": batch,
                "minibatch_size": int(min(kw.get("batch_size", 64), batch)),
                "num_epochs": int(kw.get("n_epochs", 10)),
                "lr": lr,
                "gamma": float(kw.get("gamma", 0.99)),
                "lambda_": float(kw.get("gae_lambda", 0.95)),
                "clip_param": clip,
                "entropy_coeff": float(kw.get("ent_coef", 0.0))}
    return (PPOConfig()
            .environment(env_id, env_config={"env_id": env_id, **env_kwargs})
            .env_runners(num_env_runners=int(num_env_runners), num_envs_per_env_runner=n_envs,
                         gym_env_vectorize_mode="vector_entry_point")
            .training(**training)
            .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=hidden))
            .debugging(seed=int(seed)))


def check_address(address: str | None, timeout: float = ADDRESS_TIMEOUT_SECONDS) -> None:
    """ValueError unless the Ray cluster address ``address`` ("HOST:PORT", also with a scheme
    such as ``ray://``) accepts a TCP connection within ``timeout`` seconds (``ray.init``
    itself retries an address that does not answer for a minute and more). None, "" and
    "local" (a new local instance) and "auto" (Ray finds the running cluster) are not
    checked."""
    import socket

    if address in LOCAL_ADDRESSES or address == "auto":
        return
    hint = "start one with `ray start --head`, or give no address= for a local instance"
    hostport = str(address).split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    host = host.strip("[]")  # [::1]:6379
    if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
        raise ValueError(f"address={address}: expected HOST:PORT of a Ray cluster's head "
                         f"(e.g. 127.0.0.1:6379), 'auto' for the running one, or none for a "
                         f"local instance")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:  # refused, unreachable, unknown host, TimeoutError
        raise ValueError(f"address={address}: no Ray cluster answered at {host}:{port} "
                         f"within {timeout:g} s ({type(exc).__name__}: {exc}); {hint}") from None


class _SigtermHandlerKept:
    """``ray.init`` replaces the SIGTERM handler by one that calls ``sys.exit(15)``; a Python
    handler installed before it (the console script's, which stops a command as Ctrl-C does:
    the training keeps its last checkpoint, exit 143) is put back afterwards. SIG_DFL and
    SIG_IGN are left to Ray's."""

    def __enter__(self) -> None:
        import signal
        import threading

        self.prev = None
        if threading.current_thread() is threading.main_thread():
            self.prev = signal.getsignal(signal.SIGTERM)

    def __exit__(self, *exc) -> None:
        import signal

        if callable(self.prev):
            signal.signal(signal.SIGTERM, self.prev)


def _init_ray(address: str | None, temp_dir: str | None = None) -> None:
    import ray

    if ray.is_initialized():
        return
    check_address(address)
    kw = {"include_dashboard": False, "log_to_driver": False}
    if temp_dir is not None:
        kw["_temp_dir"] = temp_dir
    if address in LOCAL_ADDRESSES:
        with _SigtermHandlerKept():
            ray.init(**kw)
    else:
        try:
            with _SigtermHandlerKept():
                ray.init(address=address, **kw)
        except ConnectionError as exc:
            raise ValueError(f"address={address}: no Ray cluster there ({exc}); start one "
                             "with `ray start --head`, or give no address= for a local "
                             "instance") from None


def _save(algo, out: str, meta: dict) -> None:
    """Replace ``out/checkpoint`` by a new save (``solvers.io.replace_dir_atomic``: a stop at
    any moment leaves a complete checkpoint, ``checkpoint`` or ``checkpoint.old``) and keep
    its record in ``meta`` (``RECORD_KEY``; the caller writes meta.json next). The new save's
    record is written into meta.json as ``PENDING_KEY`` before the swap: whichever checkpoint
    a stop leaves in place, meta.json records it."""
    def write(tmp: str) -> None:
        algo.save_to_path(os.path.abspath(tmp))
        meta[PENDING_KEY] = checkpoint_files(tmp)
        write_json_atomic(os.path.join(out, "meta.json"), meta)

    replace_dir_atomic(os.path.join(out, CHECKPOINT), write)
    meta[RECORD_KEY] = meta.pop(PENDING_KEY)


def latest_checkpoint(out: str) -> str | None:
    return complete_dir(os.path.join(out, CHECKPOINT),
                        lambda p: os.path.isfile(os.path.join(p, "rllib_checkpoint.json")))


def train_rllib(env_id: str, steps: int, out: str, n_envs: int, seed: int = 0,
                env_kwargs: dict | None = None, address: str | None = None,
                num_env_runners: int = DEFAULT_RUNNERS, hyperparams: dict | None = None,
                progress: bool = True, temp_dir: str | None = None) -> dict:
    """Train PPO on RLlib until ``steps`` env steps are sampled; returns the meta record
    (also in ``out/meta.json``). ``address``: None for a local Ray instance, "auto" or
    "HOST:PORT" for a running cluster."""
    from micropump_env.provenance import run_provenance

    from .hyperparams import describe
    from .rl import check_n_envs, check_steps

    check_env_id(env_id)
    check_n_envs(n_envs)
    steps = check_steps(steps)
    if int(num_env_runners) != num_env_runners or num_env_runners < 0:
        raise ValueError(f"num_env_runners={num_env_runners}: must be an integer >= 0")
    check_seed(seed)
    env_kwargs = check_env_kwargs(env_id, {} if env_kwargs is None else env_kwargs)
    check_address(address)  # before the folder is made
    with run_folder(out, "rllib", MANIFEST, what="training",
                    hint="continue it with resume=, or choose another out="):
        meta = {"algo": "ppo", "backend": "rllib", "env_id": env_id,
                "env_kwargs": dict(env_kwargs or {}), "steps": int(steps),
                "n_envs": int(n_envs), "num_env_runners": int(num_env_runners),
                "seed": int(seed), "address": address,
                "hyperparams": describe(hyperparams) if hyperparams else None,
                "steps_done": 0, "wall_s": 0.0,
                "provenance": run_provenance(env_id, dict(env_kwargs or {}))}
        write_json_atomic(os.path.join(out, "meta.json"), meta)
        return _run(meta, out, None, hyperparams, progress, temp_dir)


def resume_rllib(out: str, steps: int | None = None, address: str | None = None,
                 progress: bool = True, temp_dir: str | None = None) -> dict:
    """Continue an RLlib training from its checkpoint (model, optimizer, env-runner
    connector states and the step counter). RLlib unpickles the checkpoint: only in a folder
    marked as an RLlib training (``RUN_MARKER`` of kind rllib) whose checkpoint is the one its
    meta.json records (``verify_checkpoint``), decided before anything is unpickled."""
    check_address(address)  # before the folder is locked (the recorded one: in _init_ray)
    with exclusive_folder(out):
        mark = read_run_marker(out)
        if mark is None or mark["kind"] != "rllib":
            raise ValueError(f"resume={out}: not the run folder of an RLlib training (it has "
                             + ("no " + RUN_MARKER if mark is None else
                                f"the {RUN_MARKER} of a {mark['kind']} run")
                             + "); a checkpoint is unpickled only in a folder its training "
                               "marked")
        meta = read_meta(out)
        ck = verify_checkpoint(out, meta)
        if steps is not None:
            from .rl import check_steps

            meta["steps"] = check_steps(steps)
        if meta.get("steps_done", 0) >= meta["steps"]:
            raise ValueError(f"resume={out}: already at {meta['steps_done']} of "
                             f"{meta['steps']} steps; give a larger steps= to train further")
        if address is not None:
            meta["address"] = address
        from micropump_env.provenance import run_provenance

        # the code each resume ran (the run's start is "provenance"; older runs lack both)
        meta["resumed_provenance"] = [*meta.get("resumed_provenance", []), run_provenance(
            meta["env_id"], meta.get("env_kwargs"))]
        return _run(meta, out, ck, None, progress, temp_dir)


def read_meta(out: str) -> dict:
    """The meta.json of an RLlib folder (a regular file below ``MAX_META_BYTES``, a JSON
    object with backend rllib); ValueError otherwise."""
    path = os.path.join(out, "meta.json")
    try:
        meta = json.loads(_read_regular(path, out, MAX_META_BYTES))
    except ValueError as exc:
        raise ValueError(f"{path!r}: unreadable ({exc})") from None
    if not isinstance(meta, dict) or meta.get("backend") != "rllib":
        raise ValueError(f"{path!r}: not an RLlib training of `micropump train`")
    return meta


# -- checked files ----------------------------------------------------------------------------
def _read_regular(path: str, root: str, limit: int) -> bytes:
    """The bytes of ``path``, a regular file below ``limit`` bytes reached from the folder
    ``root`` through no symbolic link (``solvers.io.read_regular_file``)."""
    return read_regular_file(path, limit, root=root)


def checkpoint_files(ck: str) -> dict:
    """{path below ``ck`` ("/"-separated): SHA-256} of every file of the checkpoint folder
    ``ck``: what meta.json records (``RECORD_KEY``). ValueError for a link, a special file or
    a file above ``MAX_FILE_BYTES`` in it."""
    files = {}
    for d, dirs, names in os.walk(ck):  # os.walk does not enter linked folders: refused below
        for name in sorted(dirs + names):
            p = os.path.join(d, name)
            if os.path.islink(p):
                raise ValueError(f"{p!r}: a symbolic link in an RLlib checkpoint (refused)")
        for name in names:
            p = os.path.join(d, name)
            rel = os.path.relpath(p, ck).replace(os.sep, "/")
            files[rel] = hashlib.sha256(_read_regular(p, ck, MAX_FILE_BYTES)).hexdigest()
    return dict(sorted(files.items()))


def _records(meta: dict) -> list[dict]:
    """The checkpoint records meta.json holds (``RECORD_KEY``, ``PENDING_KEY``): each a
    {path: SHA-256 hex}; ValueError for a malformed one."""
    out = []
    for key in (RECORD_KEY, PENDING_KEY):
        rec = meta.get(key)
        if rec is None:
            continue
        if not (isinstance(rec, dict) and rec and all(
                isinstance(k, str) and isinstance(v, str) and len(v) == 64
                and all(c in "0123456789abcdef" for c in v) for k, v in rec.items())):
            raise ValueError(f"meta.json: {key} is not a record of a checkpoint's files "
                             "({path: SHA-256})")
        out.append(rec)
    return out


def _recorded_checkpoint(out: str, meta: dict, missing: str) -> tuple[str, list]:
    """The latest checkpoint of ``out`` and the records of its files in ``meta``; ValueError
    ``missing`` without a checkpoint, and naming meta.json without a record."""
    ck = latest_checkpoint(out)
    if ck is None:
        raise ValueError(missing)
    records = _records(meta)
    if not records:
        raise ValueError(f"{os.path.join(out, 'meta.json')!r}: no record of its checkpoint's "
                         f"files ({RECORD_KEY}: their SHA-256); a training of this version "
                         "writes it with every save (results/record_rllib_weights.py adds it "
                         "to a folder of an earlier version that you trust)")
    return ck, records


def verify_checkpoint(out: str, meta: dict) -> str:
    """The latest checkpoint of the RLlib folder ``out`` (``latest_checkpoint``) after a
    check that it is, file for file, one that ``meta`` (its meta.json) records: the same
    names, every one a regular file of the recorded SHA-256, no link. Reads JSON and hashes
    bytes only: what decides whether ``Algorithm.from_checkpoint`` may unpickle it. A
    checkpoint that matched the pending record (a stop right after its swap) becomes the
    record in ``meta``. ValueError naming the first difference."""
    ck, records = _recorded_checkpoint(out, meta,
                                       f"resume={out}: no RLlib checkpoint to continue from")
    if os.path.islink(ck):
        raise ValueError(f"{ck!r}: a symbolic link (refused: a run folder's files are its own)")
    files = checkpoint_files(ck)
    for rec in records:
        if files == rec:
            if rec is meta.get(PENDING_KEY):
                meta[RECORD_KEY] = meta.pop(PENDING_KEY)
            return ck
    rec = records[0]
    diff = sorted(set(files) ^ set(rec)) or sorted(k for k in files if files[k] != rec[k])
    raise ValueError(f"{ck!r}: not the checkpoint meta.json records ({diff[0]}"
                     + (f" and {len(diff) - 1} more" if len(diff) > 1 else "")
                     + ": missing, added or of another SHA-256); refused before anything in "
                       "it is read")


# -- the module's weights without unpickling code ----------------------------------------------
# numpy's own type codes of plain numbers (no object, string, void or structured dtype)
_NUMERIC_CODES = frozenset(f"{k}{n}" for k, sizes in
                           (("f", (2, 4, 8)), ("i", (1, 2, 4, 8)), ("u", (1, 2, 4, 8)),
                            ("b", (1,))) for n in sizes)


class _Dtype:
    """What the state's pickle builds for ``numpy.dtype``: a plain numeric type code and the
    byte order its state sets (numpy's dtype state of such a type is ``(3, order, None,
    None, None, -1, -1, 0)``; anything else is refused)."""

    __slots__ = ("code", "order")

    def __init__(self, code, align=False, copy=False) -> None:
        if not isinstance(code, str) or code not in _NUMERIC_CODES:
            raise pickle.UnpicklingError(f"dtype {code!r}: not a plain numeric type")
        self.code, self.order = code, "="

    def __setstate__(self, state) -> None:
        if not (isinstance(state, tuple) and len(state) == 8 and state[0] == 3
                and state[1] in ("<", ">", "|", "=") and state[2:] == (None, None, None,
                                                                        -1, -1, 0)):
            raise pickle.UnpicklingError(f"dtype state {state!r}: not a plain numeric type")
        self.order = state[1]

    def numpy(self) -> np.dtype:
        dt = np.dtype(self.code)
        return dt if self.order in ("|", "=") else dt.newbyteorder(self.order)


class _NdarrayName:
    """What the state's pickle gets for ``numpy.ndarray`` (an argument of ``_reconstruct``)."""


class _ArrayHolder:
    """An array the pickle rebuilds, built by the reader from checked bytes (``value``)."""

    __slots__ = ("value", "reader")

    def __init__(self, reader, value=None) -> None:
        self.reader, self.value = reader, value

    def __setstate__(self, state) -> None:
        # numpy's protocol-2-4 array state: (1, shape, dtype, is_fortran, raw bytes)
        if self.value is not None or not (isinstance(state, tuple) and len(state) == 5
                                          and state[0] == 1 and isinstance(state[3], bool)):
            raise pickle.UnpicklingError("an array state that is not numpy's of plain numbers")
        self.value = self.reader.array(state[4], state[2], state[1], "F" if state[3] else "C")


class _StateReader(pickle.Unpickler):
    """A pickle reader for a dict of plain numeric numpy arrays, which is what RLlib writes as
    an RL module's state. Safe because a pickle can only run code by calling a callable it
    names, and it can name a callable only through ``find_class``, which here hands out
    nothing of Python's or numpy's: for the five names numpy's and collections' pickles of
    such a dict use, it returns this module's own reconstructors (``dict``; ``_Dtype``,
    which takes a numeric type code only; ``array``, which copies raw bytes of a checked
    length into a new array), and refuses every other name. Building objects otherwise
    (``BUILD``) reaches only ``_Dtype``'s and ``_ArrayHolder``'s ``__setstate__``, which
    check what they get; the rest of the pickle language makes plain data (numbers,
    strings, bytes, tuples, lists, dicts). The arrays built may total at most ``limit`` bytes
    (a pickle can name one buffer many times)."""

    def __init__(self, data: bytes, limit: int) -> None:
        import io

        super().__init__(io.BytesIO(data))
        self.left = int(limit)

    def find_class(self, module: str, name: str):
        allowed = {("collections", "OrderedDict"): dict, ("builtins", "dict"): dict,
                   ("numpy", "dtype"): _Dtype, ("numpy", "ndarray"): _NdarrayName}
        for core in ("numpy._core", "numpy.core"):  # numpy 2's module names, and numpy 1's
            allowed[(f"{core}.numeric", "_frombuffer")] = self.frombuffer
            allowed[(f"{core}.multiarray", "_reconstruct")] = self.reconstruct
        if (module, name) not in allowed:
            raise pickle.UnpicklingError(f"{module}.{name}: not a name of a state of plain "
                                         "arrays (refused, nothing of it imported)")
        return allowed[(module, name)]

    def array(self, buf, dtype, shape, order) -> np.ndarray:
        if not isinstance(buf, (bytes, bytearray)) or not isinstance(dtype, _Dtype) or \
                not (isinstance(shape, tuple) and all(type(n) is int and n >= 0
                                                      for n in shape)) or order not in "CF":
            raise pickle.UnpicklingError("an array that is not raw bytes of a numeric type")
        dt = dtype.numpy()
        if math.prod(shape) * dt.itemsize != len(buf):
            raise pickle.UnpicklingError(f"an array of shape {shape} ({dt}) and {len(buf)} "
                                         "bytes")
        self.left -= len(buf)
        if self.left < 0:
            raise pickle.UnpicklingError("arrays larger in all than the file's limit")
        a = np.frombuffer(bytes(buf), dtype=dt).reshape(shape, order=order)
        return a.astype(dt.newbyteorder("="), copy=True)  # native order, writable, own memory

    def frombuffer(self, buf, dtype, shape, order) -> _ArrayHolder:  # protocol 5
        return _ArrayHolder(self, self.array(buf, dtype, shape, order))

    def reconstruct(self, cls, shape, typecode) -> _ArrayHolder:  # protocols 2-4
        if cls is not _NdarrayName:
            raise pickle.UnpicklingError("_reconstruct of something other than an array")
        return _ArrayHolder(self)


def read_module_state(data: bytes, name: str = "module state") -> dict:
    """The weights in the bytes of an RLlib ``module_state.pkl``: {parameter name: numpy
    array}, read by a reader that builds plain numeric arrays and dicts only (``_StateReader``:
    no class or function the file names is imported or called). ValueError naming ``name``
    for anything else (a payload, another kind of object, a damaged file)."""
    try:
        state = _StateReader(data, max(len(data), 1) * 2).load()
    except Exception as exc:
        raise ValueError(f"{name}: not a module state of plain numeric arrays "
                         f"({type(exc).__name__}: {exc})") from None
    if not (type(state) is dict and state and all(
            isinstance(k, str) and type(v) is _ArrayHolder and v.value is not None
            for k, v in dict.items(state))):
        raise ValueError(f"{name}: not a module state (a dict of named arrays)")
    return {k: v.value for k, v in dict.items(state)}


def _run(meta: dict, out: str, checkpoint: str | None, hyperparams: dict | None,
         progress: bool, temp_dir: str | None) -> dict:
    from tqdm import tqdm

    env_id = meta["env_id"]
    _init_ray(meta.get("address"), temp_dir)
    register(env_id)
    if checkpoint is None:
        algo = ppo_config(env_id, meta["env_kwargs"], meta["n_envs"], meta["seed"],
                          meta["num_env_runners"], hyperparams, meta["steps"]).build_algo()
    else:
        from ray.rllib.algorithms.algorithm import Algorithm

        algo = Algorithm.from_checkpoint(os.path.abspath(checkpoint))
        meta["resumed_from"] = meta.get("resumed_from", []) + [int(meta["steps_done"])]
    done = int(meta.get("steps_done", 0))
    wall0, t0 = float(meta.get("wall_s", 0.0)), time.perf_counter()
    if meta.get("baseline_return") is None:  # the paper's drive on the training's first seed
        from .rl import baseline_return

        meta["baseline_return"] = baseline_return(env_id, meta["env_kwargs"], meta["seed"])
    base = meta["baseline_return"]
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(os.path.join(out, TENSORBOARD), purge_step=done or None)
    bar = tqdm(total=meta["steps"], initial=done, unit="step", disable=not progress,
               desc="rllib ppo", smoothing=0.05)
    try:
        while done < meta["steps"]:
            res = algo.train()
            runners = res.get("env_runners", {})
            now = int(runners.get("num_env_steps_sampled_lifetime", done))
            bar.update(now - done)
            done = now
            ret = runners.get("episode_return_mean")
            ret = None if ret is None or not np.isfinite(ret) else float(ret)
            line = {"iteration": int(res.get("training_iteration", 0)), "env_steps": done,
                    "episode_return_mean": ret,
                    "over_baseline": None if ret is None or not base else ret / base,
                    "wall_s": wall0 + time.perf_counter() - t0}
            if ret is not None:
                writer.add_scalar("rollout/ep_rew_mean", ret, done)
                writer.add_scalar("rollout/over_baseline", line["over_baseline"], done)
                bar.set_postfix(episode_return=f"{ret:.3f}",
                                over_baseline=f"{line['over_baseline']:.2f}", refresh=False)
            writer.add_scalar("time/wall_s", line["wall_s"], done)
            writer.flush()
            _save(algo, out, meta)
            progress_log = os.path.join(out, PROGRESS)  # rewritten whole: never half a line
            old = open(progress_log).read() if os.path.isfile(progress_log) else ""
            write_atomic(progress_log, old + json.dumps(line) + "\n")
            meta.update({"steps_done": done, "wall_s": line["wall_s"],
                         "episode_return_mean": ret, "over_baseline": line["over_baseline"]})
            write_json_atomic(os.path.join(out, "meta.json"), meta)
    finally:
        bar.close()
        writer.close()
        algo.stop()
    return meta


def _module_spaces(meta: dict):
    """The observation and action spaces of one env of the training (``meta``'s env id and
    arguments), which RLlib's module was built for."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the environments)

    env_id = meta.get("env_id")
    check_env_id(env_id)
    kw = check_env_kwargs(env_id, meta.get("env_kwargs") or {}, "meta.json env_kwargs")
    env = gym.make(current_id(env_id), **kw)  # a v0 run's spaces: no deprecated id made
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _build_module(meta: dict, state: dict, name: str):
    """RLlib's PPO module as ``ppo_config`` has training build it (the network of meta.json's
    ``net_arch``, the spaces of its env), with the weights ``state``; ValueError when they do
    not fit it."""
    import torch
    from ray.rllib.core import DEFAULT_MODULE_ID

    hp = meta.get("hyperparams") or {}
    hidden = (hp.get("policy_kwargs") or {}).get("net_arch", [64, 64])
    if not (isinstance(hidden, list) and all(type(h) is int and h > 0 for h in hidden)):
        raise ValueError(f"meta.json net_arch={hidden!r}: not a list of layer sizes")
    obs_space, act_space = _module_spaces(meta)
    # the weights bound the network: one of meta.json's sizes is never allocated unless the
    # file holds as many numbers (a planted net_arch of 10**6 x 10**6 is refused here)
    widths = [int(np.prod(obs_space.shape)), *hidden]
    need = sum(a * b + b for a, b in zip(widths[:-1], widths[1:]))
    have = sum(int(v.size) for v in state.values())
    if need > have:
        raise ValueError(f"meta.json net_arch={hidden}: {need} parameters, {name} holds "
                         f"{have} numbers")
    config = ppo_config(meta["env_id"], {}, 1, 0, 0, {"policy_kwargs": {"net_arch": hidden}})
    spec = config.get_rl_module_spec(spaces={DEFAULT_MODULE_ID: (obs_space, act_space)},
                                     inference_only=False)
    module = spec.build()
    try:
        module.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()},
                               strict=True)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{name}: not the weights of the module meta.json describes "
                         f"({str(exc).splitlines()[0]})") from None
    return module.eval()


def load_policy(out: str, meta: dict | None = None):
    """The trained policy of an RLlib folder: a callable obs (n,) -> deterministic action (the
    mean of the Gaussian, clipped to [-1, 1]) with ``reset()``. Nothing of the folder is
    unpickled (module docstring): the module is rebuilt from meta.json (``meta``: that
    record, default the folder's) and only its weights are read, from a checked file of the
    recorded SHA-256 by ``read_module_state``."""
    import torch
    from ray.rllib.core.columns import Columns

    meta = read_meta(out) if meta is None else meta
    ck, records = _recorded_checkpoint(out, meta, f"{out!r}: no RLlib checkpoint")
    rel = "/".join((*MODULE_PATH, MODULE_STATE))
    path = os.path.join(ck, *MODULE_PATH, MODULE_STATE)
    data = _read_regular(path, out, MAX_FILE_BYTES)
    if not any(rec.get(rel) == hashlib.sha256(data).hexdigest() for rec in records):
        raise ValueError(f"{path!r}: not the module state meta.json records (its SHA-256 "
                         "differs: damaged, or another run's); refused before it is read")
    module = _build_module(meta, read_module_state(data, repr(path)), repr(path))

    class Policy:
        def reset(self) -> None:  # stateless (agents.baselines.rollout calls it)
            pass

        def __call__(self, obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                o = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
                dist = module.forward_inference({Columns.OBS: o})[Columns.ACTION_DIST_INPUTS]
            mean = dist.numpy()[0]
            # Gaussian inputs: means, then log stds; the mean within the action bounds
            return np.clip(mean[:mean.size // 2], -1.0, 1.0)

    return Policy()


def evaluate_rllib(out: str, episodes: int = 1, seed: int = 123,
                   env_kwargs: dict | None = None, drive: str | None = None) -> dict:
    """``micropump evaluate`` of an RLlib folder: deterministic episodes (episode k reset with
    seed + k) on the training configuration updated by ``env_kwargs``, beside the paper's
    drive and, with ``drive``, a CMA-ES drive on the same episodes (keys as
    ``agents.rl.evaluate``'s)."""
    from .rl import episode_report, play

    meta = read_meta(out)
    kw = {**meta.get("env_kwargs", {}), **(env_kwargs or {})}
    policy = load_policy(out)
    seeds = [seed + k for k in range(int(episodes))]
    returns = [play(meta["env_id"], kw, lambda env: policy, s) for s in seeds]
    return episode_report(meta["env_id"], kw, seeds, returns, drive,
                          {"algo": "ppo", "backend": "rllib", "model": latest_checkpoint(out),
                           "training_steps": meta.get("steps_done")})


def is_rllib_folder(path: str) -> bool:
    """Whether ``path`` is a training folder of the RLlib backend (its meta.json, a regular
    file of plausible size, says so)."""
    try:
        return read_meta(path) is not None
    except ValueError:
        return False
