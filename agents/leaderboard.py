"""The leaderboard of micropump-env (docs/leaderboard.md): trained agents scored on held-out
episodes at fixed training budgets, normalized between the random policy and the CMA-ES drive,
aggregated over seeds by the interquartile mean with a 95 % bootstrap interval.

The protocol (``Protocol``, version ``PROTOCOL_VERSION``):

- tasks: ``TASKS`` (the randomized peristaltic pumps of cases II and V: every episode draws
  its start offsets, trap stiffness and force bound from its seed);
- budgets: ``BUDGETS`` environment steps of training (a run counts at the budget it finished);
- evaluation: ``episodes`` held-out episodes reset with seeds ``seed0 + k`` (training seeds
  are small integers, so these are episodes the agent never trained on), each the full
  registered horizon, deterministic actions; the return of a run is the mean over them;
- normalized score: (return - random) / (CMA-ES drive - random), the random policy (uniform
  actions, seeded) and the open-loop CMA-ES drive played on the same episodes;
- aggregate per entry (task, agent recipe, budget): the interquartile mean (IQM) of the
  normalized scores of its seeds and its 95 % percentile bootstrap interval (resampling
  seeds, ``bootstrap`` resamples from ``bootstrap_seed``), as rliable's
  ``get_interval_estimates`` computes them for one task (Agarwal et al., NeurIPS 2021);
  ``min_seeds`` seeds are asked of an entry, and each row says how many it has.

``build`` turns run folders of ``micropump train`` into the table (``micropump leaderboard
RUN... --out DIR``): DIR/leaderboard.json (every number; strict JSON: ``null`` where a number
is undefined, e.g. the interval of a one-seed entry), DIR/leaderboard.md (the table),
DIR/evaluations/ (each run's and each reference's evaluation, reused while the model file, the
drive and the protocol are unchanged, so the table regenerates identically without replaying)
and, with ``variants``, DIR/references.json. DIR is a run folder of kind ``"leaderboard"``
(``solvers.io.run_folder``): new, empty, or one an earlier leaderboard wrote, which a later
one reuses (its evaluations are the cache); a folder of other files is refused.

Integrity (one entry per seed): each run is identified by its model's SHA-256 (SB3: the hash
meta.json ``saved.files`` records for ``model.zip``, checked against the file; RLlib: the
hash of the checkpoint's module files) as well as its seed. A run whose meta.json records no
seed is not on the table; nor is a run whose model is on the table already under another
folder (a copy, whatever its seed says), nor an SB3 run whose meta.json seed is not the seed
its ``model.zip`` was trained with (an edited seed), nor a second run of a seed in one entry.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np

from solvers.io import LOCK_NAME, run_folder, sha256_file, write_atomic

PROTOCOL_VERSION = "micropump-leaderboard-v1"
BUDGETS = (32768, 98304)  # training environment steps of an entry ("32k", "98k")
MIN_SEEDS = 5
EVAL_EPISODES = 16
EVAL_SEED0 = 10_000  # held-out episodes: reset seeds EVAL_SEED0 + k
BOOTSTRAP_RESAMPLES = 2000
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the tasks, each with the CMA-ES drive (K = 3 travelling wave, searched on the nominal case)
# that sets the top of the normalized score
TASKS = {
    "PeristalticPumpRandomized-v0": {
        "title": "case II, randomized",
        "cmaes_drive": "results/cmaes/wave-K3_caseII_400ev/best.json"},
    "PeristalticPumpRandomizedCaseV-v0": {
        "title": "case V, randomized",
        "cmaes_drive": "results/cmaes/wave-K3_caseV_400ev/best.json"},
}
LEADERBOARD_KIND = "leaderboard"  # the run-folder kind of an output folder (solvers.io)
LEADERBOARD_MANIFEST = ("leaderboard.json", "leaderboard.md", "references.json", "evaluations/")
LEADERBOARD_BEGIN, LEADERBOARD_END = "<!-- leaderboard:begin -->", "<!-- leaderboard:end -->"
REFERENCES = ("random", "zero", "paper", "cmaes")
REFERENCE_LABELS = {"random": "random policy (uniform actions)", "zero": "zero action",
                    "paper": "the paper's drive", "cmaes": "CMA-ES drive (open loop)"}


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How runs are scored (the defaults are the leaderboard's; tests use smaller ones)."""

    episodes: int = EVAL_EPISODES
    seed0: int = EVAL_SEED0
    horizon: int | None = None  # control intervals per episode (None: the registered one)
    bootstrap: int = BOOTSTRAP_RESAMPLES
    bootstrap_seed: int = 0
    ci: float = 0.95
    budgets: tuple = BUDGETS
    min_seeds: int = MIN_SEEDS
    version: str = PROTOCOL_VERSION

    @property
    def seeds(self) -> list[int]:
        return [self.seed0 + k for k in range(self.episodes)]

    def record(self) -> dict:
        return {**dataclasses.asdict(self), "budgets": list(self.budgets)}


# -- statistics -----------------------------------------------------------------------------
def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50 % (scipy's trim_mean at 25 %, as
    rliable)."""
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(x, dtype=float), 0.25))


def bootstrap_interval(x, stat=iqm, resamples: int = BOOTSTRAP_RESAMPLES, ci: float = 0.95,
                       seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over the entries of ``x`` (``resamples``
    resamples with replacement from a generator seeded ``seed``)."""
    x = np.asarray(x, dtype=float)
    if x.size < 2:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(int(resamples), x.size))
    stats = np.array([stat(x[i]) for i in idx])
    lo, hi = np.quantile(stats, [(1 - ci) / 2, 1 - (1 - ci) / 2])
    return float(lo), float(hi)


# -- what a run is --------------------------------------------------------------------------
def _plain(value):
    return json.loads(json.dumps(value))


def task_of(env_id: str, env_kwargs: dict | None) -> str | None:
    """The leaderboard task a training of ``env_id`` with ``env_kwargs`` played (the same
    environment class and every argument equal to the task's registered ones), or None."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the ids)

    spec = gym.spec(env_id)
    full = _plain({**spec.kwargs, **(env_kwargs or {})})
    for task in TASKS:
        ts = gym.spec(task)
        if ts.entry_point == spec.entry_point and _plain(ts.kwargs) == full:
            return task
    return None


def recipe_of(meta: dict) -> dict:
    """The agent recipe of a training (its meta.json): backend, algorithm and every
    hyperparameter except the budget; ``key`` a short fingerprint of them, ``label`` a name
    (the project's hyperparameter file it equals, if any)."""
    hp = dict(meta.get("hyperparams") or {})
    hp.pop("n_timesteps", None)
    backend = meta.get("backend", "sb3")
    body = {"backend": backend, "algo": meta["algo"], "hyperparams": hp,
            "residual": bool(meta.get("residual"))}
    key = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:10]
    return {"key": key, "label": _recipe_label(backend, meta["algo"], hp) + f" [{key}]",
            **body}


def _recipe_label(backend: str, algo: str, hp: dict) -> str:
    kw = hp.get("algo_kwargs") or {}
    name = {"sb3": "SB3", "rllib": "RLlib"}.get(backend, backend) + " " + algo.upper()
    if kw.get("use_sde"):
        std = (hp.get("policy_kwargs") or {}).get("log_std_init")
        name += " gSDE" + ("" if std is None else f" (log_std_init {std:g})")
    return name


def read_run(path: str) -> dict:
    """The meta.json of a training folder (``micropump train``, SB3 or RLlib), checked (a
    regular file of plausible size, ``policy_files.read_json_checked``)."""
    from .policy_files import read_json_checked

    try:
        meta = read_json_checked(os.path.join(path, "meta.json"))
    except ValueError as exc:
        raise ValueError(f"run {path!r}: no readable meta.json ({exc}); expected a folder "
                         "of `micropump train`") from None
    if not isinstance(meta, dict) or not {"algo", "env_id"} <= set(meta):
        raise ValueError(f"run {path!r}: meta.json is not that of `micropump train`")
    return meta


def _model_files(path: str, meta: dict) -> list[str]:
    if meta.get("backend") == "rllib":
        from .rllib import latest_checkpoint

        ck = latest_checkpoint(path)
        if ck is None:
            raise ValueError(f"run {path!r}: no RLlib checkpoint")
        return sorted(os.path.join(d, f) for d, _, fs in os.walk(ck) for f in fs)
    return [os.path.join(path, "model.zip"), os.path.join(path, "vecnormalize.pkl")]


def _file_sha256(path: str) -> str:
    """The SHA-256 of a run's file, read only once it is known to be a regular file of
    plausible size (``policy_files.read_checked``: a symbolic link to an endless special file
    would hang the hash)."""
    from .policy_files import MAX_POLICY_FILE_BYTES, read_checked

    return hashlib.sha256(read_checked(path, MAX_POLICY_FILE_BYTES)).hexdigest()


def fingerprint(files: list[str]) -> str:
    """SHA-256 over the contents of ``files`` (a model and its statistics); ValueError naming
    a file that is not a regular file of plausible size."""
    h = hashlib.sha256()
    for f in files:
        h.update(_file_sha256(f).encode())
    return h.hexdigest()


def _trained_seed(archive: bytes, path: str) -> int | None:
    """The seed stable-baselines3 recorded in a ``model.zip`` (the JSON ``data`` entry: read
    as JSON, nothing unpickled), or None where it records none."""
    import io
    import zipfile

    from .policy_files import MAX_RECORD_BYTES

    try:
        with zipfile.ZipFile(io.BytesIO(archive)) as z:
            info = z.getinfo("data")
            if info.file_size > MAX_RECORD_BYTES:
                raise ValueError(f"its data entry is {info.file_size} bytes")
            data = json.loads(z.read(info))
    except (KeyError, ValueError, zipfile.BadZipFile, RuntimeError) as exc:
        raise ValueError(f"{path!r}: not a stable-baselines3 model archive "
                         f"({type(exc).__name__}: {exc})") from None
    seed = data.get("seed") if isinstance(data, dict) else None
    return seed if isinstance(seed, int) and not isinstance(seed, bool) else None


def model_identity(path: str, meta: dict) -> str:
    """The SHA-256 that identifies the model of a training folder on the table: for SB3 the
    hash meta.json ``saved.files`` records for ``model.zip``, checked against the file (and
    the seed the archive was trained with against meta.json's ``seed``); for RLlib the hash
    of the files of the checkpoint's policy module (``rllib.MODULE_PATH``: its weights; the
    RLlib meta.json records no hash). ValueError saying why a folder has none (no record, a
    file that is not the recorded one or not a regular file, an edited seed)."""
    from .policy_files import MAX_POLICY_FILE_BYTES, read_checked

    if meta.get("backend") == "rllib":
        from .rllib import MODULE_PATH, latest_checkpoint

        ck = latest_checkpoint(path)
        if ck is None:
            raise ValueError(f"run {path!r}: no RLlib checkpoint")
        module = os.path.join(ck, *MODULE_PATH)
        if os.path.islink(module) or not os.path.isdir(module):
            raise ValueError(f"run {path!r}: its checkpoint has no policy module folder "
                             f"{os.path.join(*MODULE_PATH)}")
        h = hashlib.sha256()
        for d, dirs, names in os.walk(module):
            dirs.sort()
            for name in sorted(names):
                rel = os.path.relpath(os.path.join(d, name), module)
                h.update(f"{rel}\0{_file_sha256(os.path.join(d, name))}\0".encode())
        return h.hexdigest()
    meta_path = os.path.join(path, "meta.json")
    saved = meta.get("saved")
    files = saved.get("files") if isinstance(saved, dict) else None
    digest = files.get("model.zip") if isinstance(files, dict) else None
    if not isinstance(digest, str) or len(digest) != 64 or \
            any(c not in "0123456789abcdef" for c in digest):
        raise ValueError("meta.json records no SHA-256 of model.zip (saved.files): the model "
                         "cannot be told from another run's")
    archive = read_checked(os.path.join(path, "model.zip"), MAX_POLICY_FILE_BYTES, digest,
                           meta_path)
    trained = _trained_seed(archive, os.path.join(path, "model.zip"))
    if trained is not None and trained != meta.get("seed"):
        raise ValueError(f"meta.json says seed {meta.get('seed')!r} but its model.zip was "
                         f"trained with seed {trained} (an edited seed)")
    return digest


# -- policies of a batch of episodes ---------------------------------------------------------
class _Timing:
    """What open-loop drives read from an env: its frequency, control interval and one env's
    action space."""

    def __init__(self, venv) -> None:
        self.unwrapped = self
        self.omega, self.control_interval = venv.omega, venv.control_interval
        self.action_space = venv.single_action_space


class BatchPolicy:
    """``policy(obs (B, n_obs)) -> actions (B, n)``, ``reset()`` at the episodes' start."""

    def __init__(self, act, reset=None) -> None:
        self.act, self._reset = act, reset

    def reset(self) -> None:
        if self._reset is not None:
            self._reset()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.act(obs)


def reference_policy(name: str, venv, task: str, protocol: Protocol,
                     drive: str | None = None) -> BatchPolicy:
    """The reference ``name`` (``REFERENCES``) for the episodes of ``venv`` (``drive``: the
    CMA-ES best.json, default the task's)."""
    from .baselines import CounterRotation, SinusoidalWave
    from .cmaes import load_drive
    from .evaluators import spins_pairs
    from .waveforms import OpenLoopPolicy

    B, n = venv.num_envs, venv.single_action_space.shape[0]
    if name == "random":
        rng = [np.random.default_rng(protocol.seed0)]

        def reset() -> None:
            rng[0] = np.random.default_rng(protocol.seed0)

        return BatchPolicy(lambda obs: rng[0].uniform(-1, 1, (B, n)), reset)
    if name == "zero":
        return BatchPolicy(lambda obs: np.zeros((B, n)))
    if name == "paper":
        one = CounterRotation() if spins_pairs(task) else SinusoidalWave(_Timing(venv))
    elif name == "cmaes":
        import gymnasium as gym

        wave, x = load_drive(drive or cmaes_drive(task), task, dict(gym.spec(task).kwargs))
        one = OpenLoopPolicy(_Timing(venv), wave, x)
    else:
        raise ValueError(f"reference {name!r}: must be one of {', '.join(REFERENCES)}")
    return BatchPolicy(lambda obs: np.repeat(one()[None], B, axis=0), one.reset)


def cmaes_drive(task: str) -> str:
    """The path of the CMA-ES drive (best.json) that tops the normalized score of ``task``."""
    return os.path.join(REPO, TASKS[task]["cmaes_drive"])


def run_policy(path: str, meta: dict) -> BatchPolicy:
    """The deterministic policy of a training folder: an SB3 model with its observation
    normalization, or an RLlib module. An SB3 folder is loaded as data, each file checked
    against the SHA-256 that its meta.json records (``agents.policy_files``): a submitted
    folder runs none of its code."""
    if meta.get("backend") == "rllib":
        from .rllib import load_policy

        one = load_policy(path)
        return BatchPolicy(lambda obs: np.stack([one(o) for o in obs]))
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the ids)

    from .evaluators import check_env_id
    from .policy_files import ObsNormalizer, load_run_policy, sb3_run_files

    files = sb3_run_files(path)
    try:
        # a registered micropump id only: gym.make imports the module of a "module:Env" id
        check_env_id(meta["env_id"])
    except ValueError as exc:
        raise ValueError(f"run {path!r}: {exc}") from None
    try:  # the spaces the policy is built for: one env of the training's configuration
        env = gym.make(meta["env_id"], **(meta.get("env_kwargs") or {}))
    except (TypeError, gym.error.Error) as exc:
        raise ValueError(f"run {path!r}: its env_id and env_kwargs do not make an "
                         f"environment ({type(exc).__name__}: {exc})") from None
    try:
        policy, stats = load_run_policy(files, env.observation_space, env.action_space)
    finally:
        env.close()
    normalize = ObsNormalizer(stats)

    def act(obs: np.ndarray) -> np.ndarray:
        a, _ = policy.predict(normalize(obs), deterministic=True)
        return np.clip(a, -1.0, 1.0)

    return BatchPolicy(act)


def play(task: str, make_policy, protocol: Protocol) -> dict:
    """The held-out episodes of ``task`` played by ``make_policy(venv)`` in one native vector
    env (sub-environment k reset with seed ``seed0 + k``): each episode's return and whether
    it terminated."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    kw = {} if protocol.horizon is None else {"max_episode_steps": protocol.horizon}
    venv = gym.make_vec(task, num_envs=protocol.episodes, vectorization_mode="vector_entry_point",
                        **kw)
    try:
        policy = make_policy(venv)
        obs, _ = venv.reset(seed=protocol.seeds)
        policy.reset()
        B = protocol.episodes
        ret, done, term = np.zeros(B), np.zeros(B, dtype=bool), np.zeros(B, dtype=bool)
        while not done.all():
            obs, r, te, tr, _ = venv.step(policy(obs))
            ret += np.where(done, 0.0, r)
            term |= te & ~done
            done |= te | tr
    finally:
        venv.close()
    return {"returns": ret.tolist(), "terminated": int(term.sum())}


# -- evaluations, cached --------------------------------------------------------------------
def _cached(path: str, key: dict, compute) -> dict:
    """The evaluation stored at ``path`` when its ``key`` matches, else ``compute()`` stored
    there (atomically)."""
    from .policy_files import MAX_RECORD_BYTES, read_checked

    try:  # a regular file of plausible size only: the folder may have been tampered with
        old = json.loads(read_checked(path, MAX_RECORD_BYTES))
        if isinstance(old, dict) and old.get("key") == key:
            return old
    except (OSError, ValueError):
        pass
    out = {"key": key, **compute()}
    write_atomic(path, _json(out))
    return out


def _strict(obj):
    """``obj`` with every float that is not finite as None: JSON has no NaN."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_strict(v) for v in obj]
    return obj


def _json(obj) -> str:
    # strict JSON (allow_nan=False): an undefined number is null, never NaN
    return json.dumps(_strict(obj), indent=1, sort_keys=True, allow_nan=False) + "\n"


def _interval(ci) -> list:
    """A bootstrap interval as JSON: [lo, hi], or [None, None] where it is undefined (fewer
    than two values)."""
    return [float(v) if np.isfinite(v) else None for v in ci]


def reference_returns(task: str, protocol: Protocol, cache: str) -> dict:
    """Per reference policy its returns on the held-out episodes of ``task`` (the same
    evaluations as ``variant_references``, shared through the cache)."""
    out = {}
    for name in REFERENCES:
        key = {"protocol": protocol.record(), "task": task, "reference": name,
               "drive": sha256_file(cmaes_drive(task)) if name == "cmaes" else None}
        out[name] = _cached(os.path.join(cache, f"reference_{task}_{name}.json"), key,
                            lambda n=name: play(task, lambda v: reference_policy(n, v, task,
                                                                                 protocol),
                                                protocol))
    return out


def inspect_run(path: str, protocol: Protocol) -> dict:
    """What a training folder is on the table, without playing it: its name, recipe, seed,
    task, budget and model identity (``model_sha256``, ``model_identity``), or the reason it
    is not on the leaderboard (``skipped``)."""
    meta = read_run(path)
    name = os.path.basename(os.path.normpath(path))
    seed = meta.get("seed")
    base = {"run": name, "path": path, "algo": meta["algo"],
            "backend": meta.get("backend", "sb3"), "seed": seed,
            "steps": int(meta.get("steps_done", 0)), "recipe": recipe_of(meta)}
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        # an entry counts one run a seed: a run without its seed could be counted twice
        return {**base, "skipped": ("meta.json records no seed" if seed is None else
                                    f"meta.json seed {seed!r} is not an integer >= 0")
                + ": a run is on the table by its seed"}
    task = task_of(meta["env_id"], meta.get("env_kwargs"))
    if task is None:
        return {**base, "skipped": f"trained on {meta['env_id']} {meta.get('env_kwargs')}, "
                                   f"not a leaderboard task ({', '.join(TASKS)})"}
    target = meta.get("steps")
    if target is not None and base["steps"] < int(target):  # under way, or cut short
        return {**base, "task": task,
                "skipped": f"unfinished: {base['steps']} of its {int(target)} training "
                           "steps; resume it (micropump train ALGO --resume FOLDER)"}
    if base["steps"] not in protocol.budgets:
        return {**base, "task": task,
                "skipped": f"{base['steps']} training steps: not a budget "
                           f"({', '.join(map(str, protocol.budgets))}); finish or extend it"}
    try:
        identity = model_identity(path, meta)
        files = fingerprint(_model_files(path, meta))
    except ValueError as exc:
        return {**base, "task": task, "skipped": f"model refused: {exc}"}
    return {**base, "task": task, "model_sha256": identity, "files_sha256": files,
            "meta": meta}


def evaluate_run(path: str, protocol: Protocol, cache: str,
                 inspected: dict | None = None) -> dict:
    """A training folder on its task's held-out episodes (or the reason it is not on the
    leaderboard: ``skipped``); ``inspected``: its ``inspect_run``, if made already."""
    e = inspect_run(path, protocol) if inspected is None else dict(inspected)
    if "skipped" in e:
        return e
    meta = e.pop("meta")
    key = {"protocol": protocol.record(), "task": e["task"], "model": e.pop("files_sha256")}
    res = _cached(os.path.join(cache, f"run_{e['run']}.json"), key,
                  lambda: play(e["task"], lambda v: run_policy(path, meta), protocol))
    return {**e, "returns": res["returns"], "terminated": res["terminated"]}


# reference returns of every registered id (the task pages' "Reference returns"): the CMA-ES
# drive searched on the same pump (K = 3 wave on case II or V, the gear's Fourier K = 1)
VARIANT_DRIVES = {
    "PeristalticPump-v0": "results/cmaes/wave-K3_caseII_400ev/best.json",
    "PeristalticPumpRandomized-v0": "results/cmaes/wave-K3_caseII_400ev/best.json",
    "PeristalticPumpCaseV-v0": "results/cmaes/wave-K3_caseV_400ev/best.json",
    "PeristalticPumpRandomizedCaseV-v0": "results/cmaes/wave-K3_caseV_400ev/best.json",
    "GearPump-v0": "results/cmaes/fourier-K1-bipop_gear_160ev/best.json",
}


def variant_references(env_ids: list[str], protocol: Protocol, cache: str,
                       progress: bool = False) -> dict:
    """{env_id: {reference label: {"mean", "ci95", "episodes"}}}: the reference policies on
    the held-out episodes of each id (the CMA-ES drive where ``VARIANT_DRIVES`` has one), in
    the form ``python -m micropump_env.task_pages --references`` reads."""
    from tqdm import tqdm

    out: dict = {}
    for env_id in tqdm(env_ids, desc="variants", disable=not progress):
        drive = VARIANT_DRIVES.get(env_id)
        names = [n for n in REFERENCES if n != "cmaes" or drive]
        out[env_id] = {}
        for name in names:
            path = os.path.join(REPO, drive) if name == "cmaes" else None
            key = {"protocol": protocol.record(), "task": env_id, "reference": name,
                   "drive": sha256_file(path) if path else None}
            res = _cached(os.path.join(cache, f"reference_{env_id}_{name}.json"), key,
                          lambda n=name, p=path, e=env_id: play(
                              e, lambda v: reference_policy(n, v, e, protocol, p), protocol))
            R = np.asarray(res["returns"])
            out[env_id][REFERENCE_LABELS[name]] = {
                "mean": float(R.mean()), "episodes": int(R.size),
                "ci95": list(bootstrap_interval(R, np.mean, protocol.bootstrap, protocol.ci,
                                                protocol.bootstrap_seed))}
    return out


# -- the table ------------------------------------------------------------------------------
def is_leaderboard_folder(folder: str) -> bool:
    """Whether ``folder`` (no run marker) is a leaderboard's output folder written before
    output folders were marked (``build`` adopts it: marks it and reuses it): only the
    manifest's names, and a leaderboard.json of this protocol family or an evaluations/
    folder of evaluation files (a user's own leaderboard.md alone is not)."""
    from .policy_files import read_json_checked

    names = set(os.listdir(folder)) - {LOCK_NAME}
    if not names or not names <= {m.rstrip("/") for m in LEADERBOARD_MANIFEST}:
        return False
    cache = os.path.join(folder, "evaluations")
    if "evaluations" in names:
        if os.path.islink(cache) or not os.path.isdir(cache):
            return False
        held = os.listdir(cache)
        if not all(n.endswith(".json") and n.startswith(("run_", "reference_")) for n in held):
            return False
    if "leaderboard.json" in names:
        try:
            table = read_json_checked(os.path.join(folder, "leaderboard.json"))
        except ValueError:
            return False
        version = (table.get("protocol") or {}).get("version") if isinstance(table, dict) \
            else None
        return isinstance(version, str) and version.startswith("micropump-leaderboard-")
    return "evaluations" in names and bool(held)


def build(runs: list[str], out: str, protocol: Protocol | None = None,
          progress: bool = False, variants: list[str] | None = None) -> dict:
    """Score the training folders ``runs`` and write the table into the output folder
    ``out`` (leaderboard.json, leaderboard.md, evaluations/ and, with ``variants`` (env ids),
    references.json: ``variant_references`` of those ids). ``out`` is a run folder of kind
    ``LEADERBOARD_KIND`` (``solvers.io.run_folder``, locked while it is written): a new or
    empty folder, or one a leaderboard wrote before (reused: its evaluations are the cache;
    an unmarked one of an earlier version is recognized and marked); a folder holding other
    files, a regular file, an empty name or another kind's run folder is refused
    (``ForeignFolderError``, ``OutputFolderError``, ValueError) before anything is written.
    Returns the table (with ``references`` when ``variants`` were asked)."""
    protocol = protocol or Protocol()
    if not isinstance(out, str | os.PathLike) or not os.fspath(out):
        raise ValueError(f"out={out!r}: empty (give the leaderboard's output folder)")
    out = os.fspath(out)
    reuse = os.path.isdir(out) and bool(set(os.listdir(out)) - {LOCK_NAME})
    with run_folder(out, LEADERBOARD_KIND, LEADERBOARD_MANIFEST, new=not reuse,
                    adopt=is_leaderboard_folder, what="leaderboard") as folder:
        cache = os.path.join(folder, "evaluations")
        if os.path.islink(cache) or (os.path.lexists(cache) and not os.path.isdir(cache)):
            raise ValueError(f"out={out}: its evaluations is not a folder of its own (a "
                             "symbolic link or a file): refused")
        table = _table(runs, protocol, cache, progress)
        write_atomic(os.path.join(folder, "leaderboard.json"), _json(table))
        write_atomic(os.path.join(folder, "leaderboard.md"), markdown(table))
        if variants is not None:
            refs = variant_references(list(variants), protocol, cache, progress=progress)
            write_atomic(os.path.join(folder, "references.json"), _json(refs))
            table = {**table, "references": refs}
    return table


def replace_table(page: str, table_md: str) -> None:
    """Put the Markdown ``table_md`` (``markdown(table)``) between the leaderboard markers
    (``LEADERBOARD_BEGIN``, ``LEADERBOARD_END``) of the page ``page``, atomically; ValueError
    where the page lacks them."""
    from .policy_files import MAX_RECORD_BYTES, read_checked

    text = read_checked(page, MAX_RECORD_BYTES).decode()
    if LEADERBOARD_BEGIN not in text or LEADERBOARD_END not in text:
        raise ValueError(f"page={page}: needs the markers {LEADERBOARD_BEGIN} and "
                         f"{LEADERBOARD_END} around the table")
    head, rest = text.split(LEADERBOARD_BEGIN, 1)
    tail = rest.split(LEADERBOARD_END, 1)[1]
    write_atomic(page, f"{head}{LEADERBOARD_BEGIN}\n{table_md}{LEADERBOARD_END}{tail}")


def _table(runs: list[str], protocol: Protocol, cache: str, progress: bool) -> dict:
    from tqdm import tqdm

    found = [inspect_run(r, protocol) for r in runs]
    skipped = [{"run": e["run"], "why": e["skipped"]} for e in found if "skipped" in e]
    # one model, one place on the table: a copy of a run's folder (its seed edited or not)
    # counts once, the first by name; it is not played
    first: dict = {}
    kept = []
    for e in sorted((e for e in found if "skipped" not in e), key=lambda e: e["run"]):
        other = first.setdefault(e["model_sha256"], e)
        if other is e:
            kept.append(e)
        else:
            skipped.append({"run": e["run"], "why": (
                f"the same model (SHA-256 {e['model_sha256'][:12]}...) as {other['run']}: "
                "a model counts once, whatever the seed its meta.json says")})
    kept = [e for e in found if any(e is k for k in kept)]  # in the order given
    evals = [evaluate_run(e["path"], protocol, cache, e)
             for e in tqdm(kept, desc="runs", disable=not progress)]
    tasks = sorted({e["task"] for e in evals} | set(TASKS))
    table = {"protocol": protocol.record(), "tasks": {}, "skipped": skipped}
    for task in tasks:
        ref = reference_returns(task, protocol, cache)
        lo, hi = float(np.mean(ref["random"]["returns"])), float(np.mean(ref["cmaes"]["returns"]))
        paper = float(np.mean(ref["paper"]["returns"]))

        def norm(r: float, lo=lo, hi=hi) -> float:
            return (r - lo) / (hi - lo)

        refs = {}
        for name in REFERENCES:
            R = np.asarray(ref[name]["returns"])
            ci = bootstrap_interval(R, np.mean, protocol.bootstrap, protocol.ci,
                                    protocol.bootstrap_seed)
            refs[name] = {"label": REFERENCE_LABELS[name], "mean_return": float(R.mean()),
                          "return_ci95": _interval(ci), "normalized": norm(float(R.mean())),
                          "over_paper": float(R.mean()) / paper,
                          "terminated": ref[name]["terminated"]}
        rows = {}
        for e in (e for e in evals if e["task"] == task):
            k = (e["recipe"]["key"], e["steps"])
            rows.setdefault(k, []).append(e)
        entries = []
        for (_, steps), es in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[1][0]["recipe"]
                                                                  ["label"])):
            kept, seen = [], {}
            for e in sorted(es, key=lambda e: e["run"]):  # one run a seed: a copy counts once
                if e["seed"] in seen:
                    table["skipped"].append({"run": e["run"], "why": (
                        f"seed {e['seed']} of its entry is on the table already "
                        f"({seen[e['seed']]}): one run a seed")})
                    continue
                seen[e["seed"]] = e["run"]
                kept.append(e)
            es = sorted(kept, key=lambda e: e["seed"])
            means = np.array([np.mean(e["returns"]) for e in es])
            scores = np.array([norm(m) for m in means])
            entries.append({
                "recipe": es[0]["recipe"]["label"], "algo": es[0]["algo"],
                "backend": es[0]["backend"], "budget": steps, "seeds": [e["seed"] for e in es],
                "runs": [e["run"] for e in es], "models": [e["model_sha256"] for e in es],
                "n_seeds": len(es),
                "enough_seeds": len(es) >= protocol.min_seeds,
                "normalized": scores.tolist(), "iqm": iqm(scores),
                "iqm_ci95": _interval(bootstrap_interval(scores, iqm, protocol.bootstrap,
                                                         protocol.ci, protocol.bootstrap_seed)),
                "mean_return": float(means.mean()), "over_paper": float(means.mean()) / paper,
                "terminated": int(sum(e["terminated"] for e in es))})
        table["tasks"][task] = {"title": TASKS.get(task, {}).get("title", task),
                                "references": refs, "entries": entries}
    return table


def _ci(ci) -> str:
    lo, hi = ci
    return "-" if lo is None or not np.isfinite(lo) else f"[{lo:.2f}, {hi:.2f}]"


def markdown(table: dict) -> str:
    """The leaderboard as Markdown tables, one per task: the reference rows, then the
    entries by budget."""
    p = table["protocol"]
    lines = [f"Protocol {p['version']}: {p['episodes']} held-out episodes (reset seeds "
             f"{p['seed0']}-{p['seed0'] + p['episodes'] - 1}), score normalized between the "
             f"random policy (0) and the CMA-ES drive (1); IQM over seeds with its "
             f"{p['ci']:.0%} bootstrap interval ({p['bootstrap']} resamples); "
             f"{p['min_seeds']} seeds asked per entry.", ""]
    for task, t in table["tasks"].items():
        lines += [f"### {task} ({t['title']})", "",
                  "| agent | budget (steps) | seeds | normalized score, IQM [95% CI] | "
                  "mean return | over the paper's drive | terminated episodes |",
                  "|---|---|---|---|---|---|---|"]
        for ref in t["references"].values():
            lines.append(f"| {ref['label']} | - | - | {ref['normalized']:.2f} | "
                         f"{ref['mean_return']:.3f} {_ci(ref['return_ci95'])} | "
                         f"{ref['over_paper']:.2f} | {ref['terminated']} |")
        for e in t["entries"]:
            seeds = f"{e['n_seeds']}" + ("" if e["enough_seeds"] else
                                         f" (of {p['min_seeds']})")
            lines.append(f"| {e['recipe']} | {e['budget']} | {seeds} | **{e['iqm']:.2f}** "
                         f"{_ci(e['iqm_ci95'])} | {e['mean_return']:.3f} | "
                         f"{e['over_paper']:.2f} | {e['terminated']} |")
        lines.append("")
    if table["skipped"]:
        lines += ["Not on the table: " + "; ".join(f"`{s['run']}` ({s['why']})"
                                                    for s in table["skipped"]), ""]
    return "\n".join(lines)


__all__ = ["BOOTSTRAP_RESAMPLES", "BUDGETS", "EVAL_EPISODES", "EVAL_SEED0", "LEADERBOARD_BEGIN",
           "LEADERBOARD_END", "LEADERBOARD_KIND", "LEADERBOARD_MANIFEST", "MIN_SEEDS",
           "PROTOCOL_VERSION", "REFERENCES", "TASKS", "VARIANT_DRIVES", "BatchPolicy",
           "Protocol", "bootstrap_interval", "build", "cmaes_drive", "evaluate_run",
           "fingerprint", "inspect_run", "iqm", "is_leaderboard_folder", "markdown",
           "model_identity", "play", "read_run", "recipe_of", "reference_policy",
           "reference_returns", "replace_table", "run_policy", "task_of", "variant_references"]
