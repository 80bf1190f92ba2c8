"""The leaderboard of micropump-env (docs/leaderboard.md): trained agents scored on held-out
episodes at fixed training budgets, normalized between the random policy and the CMA-ES drive,
aggregated over seeds by the interquartile mean with a 95 % bootstrap interval.

The protocol (``Protocol``, version ``PROTOCOL_VERSION``):

- tasks: ``TASKS`` (the randomized peristaltic pumps of cases II and V: every episode draws
  its start offsets, trap stiffness and force bound from its seed);
- budgets: ``BUDGETS`` environment steps of interaction ("at most N steps"): a run is placed
  at the smallest budget its ``steps_done`` does not exceed (``Protocol.placement``; a
  2,048-step run competes at 4,096), and a run over every budget is refused with them named.
  Interaction is counted as ``agents.submissions.interaction`` says: every environment step
  the training simulated (each of a batch's environments; for a gradient method every
  forward control interval and every re-run), with the backward passes through the
  simulator and the wall time beside it in each entry's ``interaction``;
- evaluation: ``episodes`` held-out episodes reset with seeds ``seed0 + k`` (training seeds
  are small integers, so these are episodes the agent never trained on), each the full
  registered horizon, deterministic actions; the return of a run is the mean over them;
- normalized score: (return - random) / (CMA-ES drive - random), the random policy (uniform
  actions, seeded) and the open-loop CMA-ES drive played on the same episodes;
- reference rows (``reference_returns``): the random policy, the zero action, the paper's
  drive and the CMA-ES drive, and per task of ``TASKS`` the searches ``SEARCH_REFERENCES``
  (the gradient drive search's wave; the open-loop optimum's free actions of one nominal
  episode, replayed whatever the observation), each with the interaction of its search
  (``reference_interaction``);
- aggregate per entry (task, agent recipe, budget): the interquartile mean (IQM) of the
  normalized scores of its seeds and its 95 % percentile bootstrap interval (resampling
  seeds, ``bootstrap`` resamples from ``bootstrap_seed``), as rliable's
  ``get_interval_estimates`` computes them for one task (Agarwal et al., NeurIPS 2021);
  ``min_seeds`` seeds are asked of an entry, and each row says how many it has (a row with
  fewer is not in bold and shows its seeds' range, ``score_range``);
- over the tasks (``aggregate``, ``improvement``; the statistics are
  ``agents.leaderboard_stats``): per (recipe, budget) with runs on every task, the IQM of all
  its runs pooled with a stratified bootstrap interval, and per budget the probability of
  improvement P(X > Y) of the top aggregate over each other with ``min_seeds`` on every task;
  each entry keeps its runs' learning curves (``curves``), which
  ``agents.leaderboard_figures`` draws with the aggregate and the performance profiles.

Version 1 (``PROTOCOL_V1``, the same evaluation) had the budgets 32,768 and 98,304 only and
counted a run only at the budget it finished exactly; version 2 places runs at the smallest
budget they do not exceed and adds 4,096.

What is scored: a run folder of any kind of ``agents.submissions`` (stable-baselines3 and
sb3-contrib models of any algorithm, RLlib checkpoints, APG runs, plain callables), each read
as data.

``build`` turns run folders into the table (``micropump leaderboard RUN... --out DIR``):
DIR/leaderboard.json (every number; strict JSON: ``null`` where a number is undefined, e.g.
the interval of a one-seed entry), DIR/leaderboard.md (the table), DIR/evaluations/ (each
run's and each reference's evaluation, reused while what the evaluation depends on is
unchanged: the held-out episodes (``Protocol.evaluation``), the task, the files the policy is
loaded from, the drive; not the budgets nor the statistics, so the table regenerates
identically without replaying; an evaluation version 1 stored, whose key held the whole
protocol, is reused where its episodes are these and rewritten with the new key)
and, with ``variants``, DIR/references.json. DIR is a run folder of kind ``"leaderboard"``
(``solvers.io.run_folder``): new, empty, or one an earlier leaderboard wrote, which a later
one reuses (its evaluations are the cache); a folder of other files is refused.

Integrity (one entry per seed): each run is identified by its model's SHA-256 (SB3: the hash
meta.json ``saved.files`` records for ``model.zip``, checked against the file; RLlib: the
hash of the checkpoint's module files; APG: of ``policy.pt``; a callable: of its name, module
file, weights and arguments) as well as its seed. A run whose meta.json records no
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

from .leaderboard_stats import bootstrap_interval, iqm
from .policy_files import finite_number, shown

PROTOCOL_VERSION = "micropump-leaderboard-v2"
PROTOCOL_V1 = "micropump-leaderboard-v1"  # budgets 32k and 98k, a run at its exact budget
# steps of interaction an entry may take at most ("4k", "32k", "98k")
BUDGETS = (4096, 32768, 98304)
# how the held-out episodes are played (``play``); a change to it gets a new name, so that
# stored evaluations are not reused across it (version 1 of the protocol played them so)
EVALUATION_VERSION = "micropump-evaluation-v1"
MIN_SEEDS = 5
EVAL_EPISODES = 16
EVAL_SEED0 = 10_000  # held-out episodes: reset seeds EVAL_SEED0 + k
BOOTSTRAP_RESAMPLES = 2000
MAX_REASON_CHARS = 600  # a refusal on the table: one line of at most this many characters
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the tasks, each with the CMA-ES drive (K = 3 travelling wave, searched on the nominal case)
# that sets the top of the normalized score, and the searches of its reference rows
# ("gradient": the L-BFGS-B drive search's wave, "open_loop": the open-loop optimum's free
# actions of one nominal episode): files shipped with the package
# (micropump_env.reference_drives, copies of results/cmaes/NAME/best.json,
# results/gradient/NAME/best.json and results/open_loop/NAME/actions.json)
TASKS = {
    "PeristalticPumpRandomized-v0": {
        "title": "case II, randomized",
        "cmaes_drive": "wave-K3_caseII_400ev",
        "gradient": "wave-K3_caseII_lbfgs",
        "open_loop": "actions-64x6_caseII_lbfgs-from-gradient"},
    "PeristalticPumpRandomizedCaseV-v0": {
        "title": "case V, randomized",
        "cmaes_drive": "wave-K3_caseV_400ev",
        "gradient": "wave-K3_caseV_lbfgs",
        "open_loop": "actions-64x6_caseV_lbfgs-from-cmaes"},
}
LEADERBOARD_KIND = "leaderboard"  # the run-folder kind of an output folder (solvers.io)
LEADERBOARD_MANIFEST = ("leaderboard.json", "leaderboard.md", "references.json", "evaluations/")
LEADERBOARD_BEGIN, LEADERBOARD_END = "<!-- leaderboard:begin -->", "<!-- leaderboard:end -->"
REFERENCES = ("random", "zero", "paper", "cmaes")
# the reference rows of the leaderboard's tasks only (``TASKS``), each a search's result with
# its steps of interaction (``reference_interaction``): beside the agents, what a search of
# that many steps reaches
SEARCH_REFERENCES = ("gradient", "open_loop")
REFERENCE_LABELS = {"random": "random policy (uniform actions)", "zero": "zero action",
                    "paper": "the paper's drive", "cmaes": "CMA-ES drive (open loop)",
                    "gradient": "gradient drive search (open loop)",
                    "open_loop": "open-loop optimum (free actions, one nominal episode)"}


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

    def __post_init__(self) -> None:
        b = self.budgets
        if not isinstance(b, tuple | list) or not b or any(
                isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in b) or \
                list(b) != sorted(set(b)):
            raise ValueError(f"budgets={b!r}: must be increasing positive integers (steps)")

    @property
    def seeds(self) -> list[int]:
        return [self.seed0 + k for k in range(self.episodes)]

    def record(self) -> dict:
        return {**dataclasses.asdict(self), "budgets": list(self.budgets)}

    def evaluation(self) -> dict:
        """What an evaluation depends on (the key of a stored one, with the task and the
        model): the held-out episodes and how they are played; not the budgets, the seeds
        asked or the bootstrap."""
        return {"version": EVALUATION_VERSION, "episodes": self.episodes, "seed0": self.seed0,
                "horizon": self.horizon}

    def placement(self, steps: int) -> int | None:
        """The budget a run of ``steps`` steps of interaction competes at: the smallest that
        ``steps`` does not exceed ("at most N steps"), or None over every budget."""
        return next((b for b in self.budgets if steps <= b), None)


# -- what a run is --------------------------------------------------------------------------
def _plain(value):
    return json.loads(json.dumps(value))


def task_of(env_id: str, env_kwargs: dict | None) -> str | None:
    """The leaderboard task a training of ``env_id`` with ``env_kwargs`` played (the same
    environment class and every argument equal to the task's registered ones), or None."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the ids)

    from .evaluators import current_id

    # the leaderboard plays its tasks' ids, never a run's: a run of a deprecated id is read
    # under the id of the same environment (the runs trained before v1 existed record v0)
    spec = gym.spec(current_id(env_id))
    if env_kwargs is not None and not isinstance(env_kwargs, dict):
        raise ValueError(f"env_kwargs={shown(env_kwargs)}: must be a JSON object of the "
                         "environment's arguments")
    full = _plain({**spec.kwargs, **(env_kwargs or {})})
    for task in TASKS:
        ts = gym.spec(task)
        if ts.entry_point == spec.entry_point and _plain(ts.kwargs) == full:
            return task
    return None


def recipe_of(meta: dict) -> dict:
    """The agent recipe of a training (its meta.json): backend, algorithm and every
    hyperparameter except the budget (an APG run's training options, ``APG_RECIPE_KEYS``; a
    callable's name beside its hyperparameters); ``key`` a short fingerprint of them,
    ``label`` a name (the project's hyperparameter file it equals, if any)."""
    from .submissions import APG_RECIPE_KEYS

    hp = meta.get("hyperparams")
    hp = dict(hp) if isinstance(hp, dict) else {}
    for key in ("algo_kwargs", "policy_kwargs"):  # what the label reads: JSON objects
        if hp.get(key) is not None and not isinstance(hp[key], dict):
            raise ValueError(f"meta.json hyperparams {key}={shown(hp[key])}: must be a JSON "
                             "object (the algorithm's or the policy's keyword arguments)")
    std = (hp.get("policy_kwargs") or {}).get("log_std_init")
    if std is not None and finite_number(std) is None:
        raise ValueError(f"meta.json hyperparams policy_kwargs log_std_init={shown(std)}: "
                         "must be a finite number")
    hp.pop("n_timesteps", None)
    backend = meta.get("backend", "sb3")
    if meta["algo"] == "apg" and backend == "sb3":  # APG's meta.json records no backend
        backend = "apg"
        hp = {k: meta.get(k) for k in APG_RECIPE_KEYS}
    body = {"backend": backend, "algo": meta["algo"], "hyperparams": hp,
            "residual": bool(meta.get("residual"))}
    if backend == "callable":
        body["callable"] = meta.get("callable")
    key = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:10]
    return {"key": key, "label": _recipe_label(backend, meta["algo"], hp) + f" [{key}]",
            **body}


def _recipe_label(backend: str, algo: str, hp: dict) -> str:
    from .policy_files import SB3_CONTRIB_ALGORITHMS

    kw = hp.get("algo_kwargs") or {}
    if backend == "callable":  # the agent's own name (submissions.ALGO_NAME)
        return algo
    if backend == "sb3" and algo.lower() in SB3_CONTRIB_ALGORITHMS:
        backend = "sb3-contrib"
    name = {"sb3": "SB3", "rllib": "RLlib", "apg": "APG"}.get(backend, backend)
    name += "" if backend == "apg" else " " + algo.upper()
    if kw.get("use_sde"):
        std = (hp.get("policy_kwargs") or {}).get("log_std_init")
        name += " gSDE" + ("" if std is None else f" (log_std_init {std:g})")
    return name


def read_run(path: str) -> dict:
    """The meta.json of a run folder (``micropump train``, SB3 or RLlib, ``micropump train
    apg``, or any kind of ``agents.submissions``), checked (a regular file of plausible
    size, ``policy_files.read_json_checked``)."""
    from .policy_files import read_json_checked

    try:
        meta = read_json_checked(os.path.join(path, "meta.json"))
    except ValueError as exc:
        raise ValueError(f"run {path!r}: no readable meta.json ({exc}); expected a folder "
                         "of `micropump train`") from None
    if not isinstance(meta, dict) or not {"algo", "env_id"} <= set(meta) or \
            not isinstance(meta["algo"], str) or not isinstance(meta["env_id"], str):
        raise ValueError(f"run {path!r}: meta.json is not that of a run (algo and env_id, "
                         "docs/leaderboard.md, How to submit)")
    return meta


def _model_files(path: str, meta: dict, legacy: bool = False) -> list[str]:
    """The files an SB3 or RLlib run's evaluation loads (``legacy``: those version 1 of the
    protocol keyed its evaluations by: an SB3 run's model.zip and vecnormalize.pkl)."""
    if meta.get("backend") == "rllib":
        from .rllib import latest_checkpoint

        ck = latest_checkpoint(path)
        if ck is None:
            raise ValueError(f"run {path!r}: no RLlib checkpoint")
        return sorted(os.path.join(d, f) for d, _, fs in os.walk(ck) for f in fs)
    return [os.path.join(path, "model.zip"),
            os.path.join(path, "vecnormalize.pkl" if legacy else "vecnormalize.json")]


def _evaluated_files(path: str, meta: dict, kind: str, identity: str) -> tuple[str, str | None]:
    """(the fingerprint of what a run's evaluation loads, the one version 1 of the protocol
    stored its evaluation under, or None where there is none): for APG and callable runs
    their identity covers it all."""
    if kind in ("apg", "callable"):
        return identity, None
    now = fingerprint(_model_files(path, meta))
    if kind == "rllib":
        return now, now
    try:
        return now, fingerprint(_model_files(path, meta, legacy=True))
    except ValueError:  # no vecnormalize.pkl (a run not of `micropump train`): none stored
        return now, None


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


def _trained_record(archive: bytes, path: str) -> tuple[int | None, int | None]:
    """(the seed, the steps ``num_timesteps``) stable-baselines3 recorded in a ``model.zip``
    (the JSON ``data`` entry: read as JSON, nothing unpickled), each None where it records
    none."""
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
    def count(key: str) -> int | None:
        v = data.get(key) if isinstance(data, dict) else None
        return v if isinstance(v, int) and not isinstance(v, bool) else None

    return count("seed"), count("num_timesteps")


def model_identity(path: str, meta: dict, resolved=None) -> str:
    """The SHA-256 that identifies the model of a run folder on the table: for SB3 the
    hash meta.json ``saved.files`` records for ``model.zip``, checked against the file (and
    the seed and the steps the archive was trained with against meta.json's ``seed`` and
    ``steps_done``); for RLlib the hash
    of the files of the checkpoint's policy module (``rllib.MODULE_PATH``: its weights; the
    RLlib meta.json records no hash); for APG the hash of ``policy.pt`` (a record of the same
    training); for a callable run the hash of its callable (``resolved``, a
    ``submissions.ResolvedCallable``; default: located with no grants), module file, weights
    and arguments. ValueError saying why a folder has none (no record, a file that is not
    the recorded one or not a regular file, an edited seed, a callable not allowed)."""
    from .policy_files import MAX_POLICY_FILE_BYTES, read_checked
    from .submissions import apg_identity, callable_identity, kind_of, resolve_callable

    kind = kind_of(meta)
    if kind == "apg":
        return apg_identity(path, meta)
    if kind == "callable":
        if resolved is None:
            resolved = resolve_callable(meta.get("callable"), (), (path,))
        return callable_identity(path, meta, resolved)
    if kind == "rllib":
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
    trained, steps = _trained_record(archive, os.path.join(path, "model.zip"))
    if trained is not None and trained != meta.get("seed"):
        raise ValueError(f"meta.json says seed {shown(meta.get('seed'))} but its model.zip "
                         f"was trained with seed {trained} (an edited seed)")
    # the steps place a run at a budget: meta.json's must be the model's own (SB3 counts
    # every environment step of the training in num_timesteps, as steps_done counts them)
    if steps is None or steps != meta.get("steps_done"):
        raise ValueError(f"meta.json says steps_done {shown(meta.get('steps_done'))} but its "
                         "model.zip was trained for "
                         f"{'an unrecorded number of' if steps is None else f'{steps:,}'} "
                         "steps (num_timesteps in its data): a run is placed at a budget by "
                         "the steps its model took")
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
    """The reference ``name`` (``REFERENCES`` or ``SEARCH_REFERENCES``) for the episodes of
    ``venv`` (``drive``: the CMA-ES best.json, default the task's; for a search reference its
    file, default the task's shipped one). The open-loop optimum replays its actions
    interval by interval whatever the observation: an episode longer than them (``horizon``)
    is a ValueError."""
    from .baselines import CounterRotation, SinusoidalWave
    from .cmaes import load_drive
    from .evaluators import spins_pairs
    from .waveforms import ActionSequence, OpenLoopPolicy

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
    elif name in ("cmaes", "gradient"):
        import gymnasium as gym

        path = drive or (cmaes_drive(task) if name == "cmaes" else search_file(task, name))
        wave, x = load_drive(path, task, dict(gym.spec(task).kwargs))
        one = OpenLoopPolicy(_Timing(venv), wave, x)
    elif name == "open_loop":
        import gymnasium as gym

        one = ActionSequence.from_file(drive or search_file(task, name), n)
        horizon = protocol.horizon or gym.spec(task).max_episode_steps
        if horizon is None or horizon > one.intervals:
            raise ValueError(f"reference {name!r}: horizon={horizon} control intervals, the "
                             f"open-loop optimum has actions for {one.intervals}")
    else:
        raise ValueError(f"reference {name!r}: must be one of "
                         f"{', '.join(REFERENCES + SEARCH_REFERENCES)}")
    return BatchPolicy(lambda obs: np.repeat(one()[None], B, axis=0), one.reset)


def cmaes_drive(task: str) -> str:
    """The path of the CMA-ES drive (best.json) that tops the normalized score of ``task``:
    the package's copy (``micropump_env.reference_drives``), so that scoring works from an
    installed wheel."""
    from micropump_env.reference_drives import reference_drive

    return reference_drive(TASKS[task]["cmaes_drive"])


def search_file(task: str, name: str) -> str:
    """The path of the shipped file of the search reference ``name``
    (``SEARCH_REFERENCES``) of ``task`` (a key of ``TASKS``): the gradient search's
    best.json or the open-loop optimum's actions.json."""
    from micropump_env.reference_drives import reference_drive

    if name not in SEARCH_REFERENCES:
        raise ValueError(f"name={name!r}: must be one of {', '.join(SEARCH_REFERENCES)}")
    if task not in TASKS:
        raise ValueError(f"task={task!r}: must be one of {', '.join(TASKS)}")
    return reference_drive(TASKS[task][name])


def _steps_per_period(task: str) -> int:
    """Control intervals per drive period of ``task`` (the searches' episodes: the nominal
    case of the same pump, whose period and control interval the randomization leaves)."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    env = gym.make(task)
    try:
        base = env.unwrapped
        return int(round(base.period / base.control_interval))
    finally:
        env.close()


def _search_interaction(path: str, task: str) -> dict:
    """The interaction of the search that wrote the shipped file ``path`` (counted as
    ``agents.submissions.interaction`` counts a training's: every environment step it
    simulated). A drive search's best.json: ``evaluations`` episodes of ``periods`` drive
    periods (``config.periods``; a CMA-ES record from before it stored its configuration
    ran the objective's default), each one backward pass for the gradient search
    (``method`` L-BFGS-B), none for CMA-ES. An open-loop optimum's actions.json:
    ``evaluations`` episodes of ``intervals`` intervals, a backward pass each, plus the
    search of the drive it started from (``initial``, where that is a shipped drive). The
    evaluations that only report (the paper's drive as a baseline, the best drive or actions
    confirmed on the numpy env) choose nothing and are not counted. ``wall_s`` in seconds,
    None where the record has none."""
    import dataclasses as dc

    from micropump_env.reference_drives import name_of_record, reference_drive

    from .evaluators import DriveObjective

    with open(path, encoding="utf-8") as f:
        rec = json.load(f)
    evaluations = int(rec["evaluations"])
    wall = finite_number(rec.get("wall_s"))
    if "actions" in rec:
        steps, backward = evaluations * int(rec["intervals"]), evaluations
        out = {"env_steps": steps, "backward_passes": backward, "wall_s": wall,
               "evaluations": evaluations, "steps_per_evaluation": int(rec["intervals"])}
        start = name_of_record(str(rec.get("initial")))
        if start is not None:
            first = _search_interaction(reference_drive(start), task)
            out.update(env_steps=steps + first["env_steps"],
                       backward_passes=backward + first["backward_passes"],
                       wall_s=None if wall is None or first["wall_s"] is None
                       else wall + first["wall_s"],
                       initial={"drive": start, **first})
        return out
    default = next(f.default for f in dc.fields(DriveObjective) if f.name == "periods")
    periods = int((rec.get("config") or {}).get("periods", default))
    per = periods * _steps_per_period(task)
    gradient = rec.get("method") == "L-BFGS-B"
    return {"env_steps": evaluations * per, "backward_passes": evaluations if gradient else 0,
            "wall_s": wall, "evaluations": evaluations, "steps_per_evaluation": per}


def reference_interaction(task: str, name: str) -> dict | None:
    """The interaction of the search behind the reference ``name`` of ``task``
    (``_search_interaction``: ``env_steps``, ``backward_passes``, ``wall_s`` and how they
    were counted): the CMA-ES drive's and the search references' (``SEARCH_REFERENCES``);
    None for the references that no search found (random, zero, the paper's drive)."""
    if name == "cmaes":
        return _search_interaction(cmaes_drive(task), task)
    if name in SEARCH_REFERENCES:
        return _search_interaction(search_file(task, name), task)
    return None


def _spaces(path: str, meta: dict):
    """(observation space, action space) of one env of a run's training configuration: the
    spaces its policy is built for."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the ids)

    from .evaluators import check_env_id, current_id

    try:
        # a registered micropump id only: gym.make imports the module of a "module:Env" id
        check_env_id(meta["env_id"])
    except ValueError as exc:
        raise ValueError(f"run {path!r}: {exc}") from None
    kw = meta.get("env_kwargs") or {}
    try:
        if not isinstance(kw, dict):
            raise TypeError(f"env_kwargs {kw!r} is not a JSON object")
        env = gym.make(current_id(meta["env_id"]), **kw)
    except (TypeError, gym.error.Error) as exc:
        raise ValueError(f"run {path!r}: its env_id and env_kwargs do not make an "
                         f"environment ({type(exc).__name__}: {exc})") from None
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def run_policy(path: str, meta: dict, resolved=None, num_envs: int = 1) -> BatchPolicy:
    """The deterministic policy of a run folder (``agents.submissions``, each kind read as
    data, each file checked against the SHA-256 that the run's record lists: a submitted
    folder runs none of its code): an SB3 or sb3-contrib model with its observation
    normalization (a recurrent one with its state, reset at the episodes' start), an RLlib
    module, an APG policy, or a callable (``resolved``: its ``ResolvedCallable``, default
    located with no grants; one policy a sub-environment, ``num_envs`` made at once)."""
    from .submissions import kind_of, load_apg, load_callable, resolve_callable

    kind = kind_of(meta)
    if kind == "rllib":
        from .rllib import load_policy

        one = load_policy(path)
        return BatchPolicy(lambda obs: np.stack([one(o) for o in obs]))
    if kind == "callable":
        if resolved is None:
            resolved = resolve_callable(meta.get("callable"), (), (path,))
        act, reset = load_callable(path, meta, resolved, *_spaces(path, meta), int(num_envs))
        return BatchPolicy(act, reset)
    if kind == "apg":
        actor = load_apg(path, meta, *_spaces(path, meta))
        return BatchPolicy(lambda obs: np.clip(actor(obs), -1.0, 1.0))
    from .policy_files import ObsNormalizer, load_run_policy, sb3_run_files

    files = sb3_run_files(path)
    obs_space, act_space = _spaces(path, meta)
    policy, stats = load_run_policy(files, obs_space, act_space)
    normalize = ObsNormalizer(stats)
    # a recurrent policy's state (RecurrentPPO's LSTM; None for the others, which ignore it)
    memory: dict = {"state": None, "start": True}

    def act(obs: np.ndarray) -> np.ndarray:
        start = np.full(len(obs), memory["start"])
        a, memory["state"] = policy.predict(normalize(obs), state=memory["state"],
                                            episode_start=start, deterministic=True)
        memory["start"] = False
        return np.clip(a, -1.0, 1.0)

    def reset() -> None:
        memory.update(state=None, start=True)

    return BatchPolicy(act, reset)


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
def _evaluation_key(protocol: Protocol, **fields) -> dict:
    """The key of a stored evaluation: what it depends on (``Protocol.evaluation``, the task,
    the model or reference) and nothing else."""
    return {"evaluation": protocol.evaluation(), **fields}


def _v1_key_matches(old: dict, evaluation: dict, fields: dict) -> bool:
    """Whether a key that version 1 of the protocol wrote (the whole protocol record in it)
    is of the same evaluation: its episodes, start seed and horizon are those of
    ``evaluation`` (``Protocol.evaluation``; version 1 played them as
    ``EVALUATION_VERSION`` does), its other fields ``fields`` (the v1 model fingerprint,
    the task, the reference and drive)."""
    p = old.get("protocol")
    if not isinstance(p, dict) or p.get("version") != PROTOCOL_V1 or \
            set(old) != {"protocol", *fields} or evaluation.get("version") != EVALUATION_VERSION:
        return False
    return all(p.get(k) == evaluation[k] for k in ("episodes", "seed0", "horizon")) and \
        all(old[k] == v for k, v in fields.items())


def _cached(path: str, key: dict, compute, v1: dict | None = None) -> dict:
    """The evaluation stored at ``path`` when its ``key`` matches, else ``compute()`` stored
    there (atomically). ``v1``: the fields of the key version 1 of the protocol stored the
    same evaluation under (``_v1_key_matches``); such a stored evaluation is reused and
    rewritten with ``key``."""
    from micropump_env import run_provenance

    from .policy_files import MAX_RECORD_BYTES, read_checked

    try:  # a regular file of plausible size only: the folder may have been tampered with
        old = json.loads(read_checked(path, MAX_RECORD_BYTES))
        if isinstance(old, dict) and old.get("key") == key:
            return old
        if v1 is not None and isinstance(old, dict) and isinstance(old.get("key"), dict) and \
                _v1_key_matches(old["key"], key["evaluation"], v1) and \
                {"returns", "terminated"} <= set(old):
            out = {**old, "key": key}
            write_atomic(path, _json(out))
            return out
    except (OSError, ValueError):
        pass
    out = {"key": key, **compute(), "provenance": run_provenance(key.get("task"))}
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
    evaluations as ``variant_references``, shared through the cache), and for a task of
    ``TASKS`` the search references' (``SEARCH_REFERENCES``), each cached in its own file
    under the SHA-256 of its shipped drive or actions."""
    out = {}
    for name in REFERENCES:
        fields = {"task": task, "reference": name,
                  "drive": sha256_file(cmaes_drive(task)) if name == "cmaes" else None}
        out[name] = _cached(os.path.join(cache, f"reference_{task}_{name}.json"),
                            _evaluation_key(protocol, **fields),
                            lambda n=name: play(task, lambda v: reference_policy(n, v, task,
                                                                                 protocol),
                                                protocol), v1=fields)
    for name in (n for n in SEARCH_REFERENCES if n in TASKS.get(task, {})):
        fields = {"task": task, "reference": name, "drive": sha256_file(search_file(task, name))}
        out[name] = _cached(os.path.join(cache, f"reference_{task}_{name}.json"),
                            _evaluation_key(protocol, **fields),
                            lambda n=name: play(task, lambda v: reference_policy(n, v, task,
                                                                                 protocol),
                                                protocol))
    return out


def _budgets_text(budgets) -> str:
    return ", ".join(f"{b:,}" for b in budgets)


def inspect_run(path: str, protocol: Protocol, callables=(), untrusted=None,
                name: str | None = None) -> dict:
    """What a run folder is on the table, without playing it: its name, kind, recipe, seed,
    task, steps of interaction (``steps``, ``interaction``), the budget it is placed at
    (``budget``, ``Protocol.placement``), model identity (``model_sha256``,
    ``model_identity``) and a ``note`` where it is scored with one
    (``submissions.unrecorded_weights``), or the reason it is not on the leaderboard
    (``skipped``: a folder whose meta.json is unreadable or not a run's among them; a path
    that is not a folder is a ValueError). ``callables``: the ``module:function`` names the
    caller allows a callable run to import (``submissions.resolve_callable``);
    ``untrusted``: the handed-in folders no imported module may lie in or beside (default:
    this run's); ``name``: the run's name on the table (default: its folder's name;
    ``run_names``)."""
    from .evaluators import env_ids
    from .submissions import (
        check_algo_name,
        interaction,
        kind_of,
        resolve_callable,
        unrecorded_weights,
    )

    if name is None:
        name = os.path.basename(os.path.normpath(path))
    if not os.path.isdir(path):  # the caller's argument, not a folder's data
        raise ValueError(f"run {path!r}: not a folder (expected a run folder of `micropump "
                         "train` or of docs/leaderboard.md, How to submit)")
    try:  # one folder's meta.json (a FIFO, a folder, not a run's) refuses that run alone
        meta = read_run(path)
    except ValueError as exc:
        return {"run": name, "path": path, "skipped": str(exc)}
    seed = meta.get("seed")
    base = {"run": name, "path": path, "algo": meta["algo"],
            "backend": meta.get("backend", "sb3"), "seed": seed}
    try:
        kind = kind_of(meta)
        check_algo_name(meta["algo"])  # a name the table can show
        base.update(kind=kind, recipe=recipe_of(meta), interaction=interaction(meta, kind))
    except ValueError as exc:
        return {**base, "skipped": str(exc)}
    steps = meta.get("steps_done")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        # an entry counts one run a seed: a run without its seed could be counted twice
        return {**base, "skipped": ("meta.json records no seed" if seed is None else
                                    f"meta.json seed {shown(seed)} is not an integer >= 0")
                + ": a run is on the table by its seed"}
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        return {**base, "skipped": f"meta.json steps_done={shown(steps)}: must be the steps "
                                   "of interaction the training took (an integer >= 0): a "
                                   "run is placed at a budget by them"}
    base["steps"] = steps
    if meta["env_id"] not in env_ids():  # (gym.spec of another id: gymnasium's error)
        return {**base, "skipped": f"trained on {shown(meta['env_id'])}, not a micropump id"}
    try:
        task = task_of(meta["env_id"], meta.get("env_kwargs"))
    except ValueError as exc:
        return {**base, "skipped": f"meta.json {exc}"}
    if task is None:
        return {**base, "skipped": f"trained on {meta['env_id']} "
                                   f"{shown(meta.get('env_kwargs'))}, not a leaderboard task "
                                   f"({', '.join(TASKS)})"}
    target = meta.get("steps")
    if isinstance(target, int) and not isinstance(target, bool) and steps < target:
        how = {"apg": "micropump train apg --out FOLDER --resume",
               "callable": "your training"}.get(kind, "micropump train ALGO --resume FOLDER")
        return {**base, "task": task,  # under way, or cut short
                "skipped": f"unfinished: {steps} of its {target} training steps; resume it "
                           f"({how})"}
    budget = protocol.placement(steps)
    if budget is None:
        return {**base, "task": task,
                "skipped": f"{steps:,} steps of interaction: over every budget of the "
                           f"protocol (at most {_budgets_text(protocol.budgets)} steps)"}
    try:
        resolved = None
        if kind == "callable":
            resolved = resolve_callable(meta.get("callable"), callables,
                                        (path,) if untrusted is None else untrusted)
        identity = model_identity(path, meta, resolved)
        files, v1_files = _evaluated_files(path, meta, kind, identity)
    except ValueError as exc:
        return {**base, "task": task, "skipped": f"model refused: {exc}"}
    return {**base, "task": task, "budget": budget, "model_sha256": identity,
            "files_sha256": files, "v1_files_sha256": v1_files, "meta": meta,
            "resolved": resolved, "note": unrecorded_weights(meta, kind)}


def evaluate_run(path: str, protocol: Protocol, cache: str,
                 inspected: dict | None = None, callables=()) -> dict:
    """A run folder on its task's held-out episodes (or the reason it is not on the
    leaderboard: ``skipped``, also for a policy that its loader refuses or that fails while
    it plays); ``inspected``: its ``inspect_run``, if made already; ``callables``: as
    ``inspect_run``'s. The evaluation is stored in ``cache`` under the key of what it
    depends on (``_evaluation_key``; one that version 1 stored is reused)."""
    e = inspect_run(path, protocol, callables) if inspected is None else dict(inspected)
    if "skipped" in e:
        return e
    meta, resolved = e.pop("meta"), e.pop("resolved")
    files, v1_files = e.pop("files_sha256"), e.pop("v1_files_sha256")
    key = _evaluation_key(protocol, task=e["task"], model=files)
    try:
        res = _cached(os.path.join(cache, _cache_name(e["run"])), key,
                      lambda: play(e["task"], lambda v: run_policy(path, meta, resolved,
                                                                   v.num_envs), protocol),
                      v1=None if v1_files is None else {"task": e["task"], "model": v1_files})
    except ValueError as exc:
        return {**e, "skipped": f"model refused: {exc}"}
    return {**e, "returns": res["returns"], "terminated": res["terminated"]}


# reference returns of every registered id (the task pages' "Reference returns"): the CMA-ES
# drive searched on the same pump (K = 3 wave on case II or V, the gear's Fourier K = 1), by
# its name in micropump_env.reference_drives; a deprecated id that makes the same environment
# as its replacement (PeristalticPump-v0 of -v1) has the replacement's drive
VARIANT_DRIVES = {
    "PeristalticPump-v1": "wave-K3_caseII_400ev",
    "PeristalticPumpRandomized-v0": "wave-K3_caseII_400ev",
    "PeristalticPumpCaseV-v0": "wave-K3_caseV_400ev",
    "PeristalticPumpRandomizedCaseV-v0": "wave-K3_caseV_400ev",
    "GearPump-v1": "fourier-K1-bipop_gear_160ev",
    "PeristalticPump-v0": "wave-K3_caseII_400ev",
    "GearPump-v0": "fourier-K1-bipop_gear_160ev",
}


def reference_ids(env_id: str) -> tuple[str, str]:
    """(the id whose episodes are played, the id the evaluation is stored under) for the
    reference returns of ``env_id``. A deprecated id that makes the same environment as its
    replacement (``micropump_env.DEPRECATED``: ``PeristalticPump-v0`` and ``-v1``) shares one
    evaluation with it: played on the replacement (the current id: no deprecation warning)
    and stored under the deprecated id, where the evaluations of the v0 ids were stored
    before their v1 ids existed, so that those are reused, not replayed. Any other id: itself
    twice."""
    from micropump_env import DEPRECATED

    from .evaluators import current_id

    played = current_id(env_id)
    stored = [old for old, dep in DEPRECATED.items() if dep.same_env and
              dep.replacement == played]
    return played, (stored[0] if stored else played)


def variant_references(env_ids: list[str], protocol: Protocol, cache: str,
                       progress: bool = False) -> dict:
    """{env_id: {reference label: {"mean", "ci95", "episodes"}}}: the reference policies on
    the held-out episodes of each id (the CMA-ES drive where ``VARIANT_DRIVES`` has one), in
    the form ``docs/_scripts/gen_task_pages.py --references`` reads. An id and the deprecated
    id that makes the same environment share one evaluation (``reference_ids``)."""
    from tqdm import tqdm

    from micropump_env.reference_drives import reference_drive

    out: dict = {}
    for env_id in tqdm(env_ids, desc="variants", disable=not progress):
        drive = VARIANT_DRIVES.get(env_id)
        names = [n for n in REFERENCES if n != "cmaes" or drive]
        played, stored = reference_ids(env_id)
        out[env_id] = {}
        for name in names:
            path = reference_drive(drive) if name == "cmaes" else None
            fields = {"task": stored, "reference": name,
                      "drive": sha256_file(path) if path else None}
            res = _cached(os.path.join(cache, f"reference_{stored}_{name}.json"),
                          _evaluation_key(protocol, **fields),
                          lambda n=name, p=path, e=played: play(
                              e, lambda v: reference_policy(n, v, e, protocol, p), protocol),
                          v1=fields)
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
          progress: bool = False, variants: list[str] | None = None,
          callables=()) -> dict:
    """Score the training folders ``runs`` and write the table into the output folder
    ``out`` (leaderboard.json, leaderboard.md, evaluations/ and, with ``variants`` (env ids),
    references.json: ``variant_references`` of those ids). ``out`` is a run folder of kind
    ``LEADERBOARD_KIND`` (``solvers.io.run_folder``, locked while it is written): a new or
    empty folder, or one a leaderboard wrote before (reused: its evaluations are the cache;
    an unmarked one of an earlier version is recognized and marked); a folder holding other
    files, a regular file, an empty name or another kind's run folder is refused
    (``ForeignFolderError``, ``OutputFolderError``, ValueError) before anything is written.
    ``callables``: the ``module:function`` names a callable run may import (the person
    running the leaderboard names them: ``submissions.resolve_callable``). Returns the table
    (with ``references`` when ``variants`` were asked)."""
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
        table = _table(runs, protocol, cache, progress, tuple(callables))
        write_atomic(os.path.join(folder, "leaderboard.json"), _json(table))
        write_atomic(os.path.join(folder, "leaderboard.md"), markdown(table))
        if variants is not None:
            refs = variant_references(list(variants), protocol, cache, progress=progress)
            write_atomic(os.path.join(folder, "references.json"), _json(refs))
            table = {**table, "references": refs}
    return table


def check_page(page: str) -> str:
    """The text of the Markdown page ``page`` that the table goes into (``replace_table``),
    checked so that a page the table cannot go into is refused before any run is played: a
    regular file (not a symbolic link: the page is replaced by a file of its own) of at most
    ``MAX_RECORD_BYTES``, UTF-8, holding both markers (``LEADERBOARD_BEGIN``,
    ``LEADERBOARD_END``, in that order). ValueError naming ``page=``."""
    from .policy_files import MAX_RECORD_BYTES, read_checked

    try:
        text = read_checked(page, MAX_RECORD_BYTES).decode("utf-8")
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"page={page}: {exc}") from None
    begin = text.find(LEADERBOARD_BEGIN)
    if begin < 0 or text.find(LEADERBOARD_END, begin) < 0:
        raise ValueError(f"page={page}: needs the markers {LEADERBOARD_BEGIN} and "
                         f"{LEADERBOARD_END} around the table")
    return text


def replace_table(page: str, table_md: str) -> None:
    """Put the Markdown ``table_md`` (``markdown(table)``) between the leaderboard markers
    (``LEADERBOARD_BEGIN``, ``LEADERBOARD_END``) of the page ``page``, atomically; ValueError
    where the page is not one the table can go into (``check_page``)."""
    text = check_page(page)
    head, rest = text.split(LEADERBOARD_BEGIN, 1)
    tail = rest.split(LEADERBOARD_END, 1)[1]
    write_atomic(page, f"{head}{LEADERBOARD_BEGIN}\n{table_md}{LEADERBOARD_END}{tail}")


def run_names(paths: list[str]) -> list[str]:
    """The name of each run folder of ``paths`` on the table (its entries, its stored
    evaluation ``_cache_name``, the learning curves): the folder's name, or where runs of
    one name are handed in (``alice/s0``, ``bob/s0``), as many of the last parts of its
    path as tell it from the others. A folder given twice has one name twice (the second is
    a copy: ``_table`` counts a model once)."""
    parts = [os.path.abspath(p).split(os.sep) for p in paths]
    out = []
    for k, (path, mine) in enumerate(zip(paths, parts, strict=True)):
        base = os.path.basename(os.path.normpath(path))
        others = [q for j, q in enumerate(parts) if j != k and q != mine]
        if not any(q[-1] == mine[-1] for q in others):
            out.append(base)  # the name it always had: its stored evaluation is reused
            continue
        n = 2
        while n < len(mine) and any(q[-n:] == mine[-n:] for q in others):
            n += 1
        out.append("/".join(mine[-n:]))
    return out


def _cache_name(run: str) -> str:
    """The file of a run's stored evaluation in evaluations/: ``run_NAME.json`` (a name of
    several path parts, ``run_names``, with ``/`` written ``%2F``)."""
    return f"run_{run.replace('/', '%2F')}.json"


def _reason(text: str) -> str:
    """A refusal as the table lists it: one line, at most ``MAX_REASON_CHARS`` (a value a
    folder holds may be of any size)."""
    line = " ".join(part.strip() for part in str(text).splitlines() if part.strip())
    return line if len(line) <= MAX_REASON_CHARS else \
        f"{line[:MAX_REASON_CHARS]}... ({len(line)} characters)"


def _table(runs: list[str], protocol: Protocol, cache: str, progress: bool,
           callables=()) -> dict:
    from tqdm import tqdm

    from .leaderboard_figures import learning_curve

    # a callable's module may lie in none of the handed-in folders (nor beside one)
    found = [inspect_run(r, protocol, callables, untrusted=tuple(runs), name=n)
             for r, n in zip(runs, run_names(runs), strict=True)]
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
    metas = {e["run"]: e["meta"] for e in kept}  # (for the learning curves)
    evals = [evaluate_run(e["path"], protocol, cache, e)
             for e in tqdm(kept, desc="runs", disable=not progress)]
    skipped += [{"run": e["run"], "why": e["skipped"]} for e in evals if "skipped" in e]
    evals = [e for e in evals if "skipped" not in e]
    tasks = sorted({e["task"] for e in evals} | set(TASKS))
    table = {"protocol": protocol.record(), "tasks": {}, "skipped": skipped}
    for task in tasks:
        ref = reference_returns(task, protocol, cache)
        lo, hi = float(np.mean(ref["random"]["returns"])), float(np.mean(ref["cmaes"]["returns"]))
        paper = float(np.mean(ref["paper"]["returns"]))

        def norm(r: float, lo=lo, hi=hi) -> float:
            return (r - lo) / (hi - lo)

        refs = {}
        for name in ref:  # REFERENCES, then the task's SEARCH_REFERENCES
            R = np.asarray(ref[name]["returns"])
            ci = bootstrap_interval(R, np.mean, protocol.bootstrap, protocol.ci,
                                    protocol.bootstrap_seed)
            refs[name] = {"label": REFERENCE_LABELS[name], "mean_return": float(R.mean()),
                          "return_ci95": _interval(ci), "normalized": norm(float(R.mean())),
                          "over_paper": float(R.mean()) / paper,
                          "terminated": ref[name]["terminated"]}
            found = reference_interaction(task, name) if task in TASKS else None
            if found is not None:  # the steps of its search (None: no search found it)
                refs[name]["interaction"] = found
        rows = {}
        for e in (e for e in evals if e["task"] == task):
            k = (e["recipe"]["key"], e["budget"])  # placed: at most that many steps
            rows.setdefault(k, []).append(e)
        entries = []
        for (_, budget), es in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[1][0]["recipe"]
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
                "recipe": es[0]["recipe"]["label"], "recipe_key": es[0]["recipe"]["key"],
                "algo": es[0]["algo"],
                "backend": es[0]["backend"], "budget": budget, "seeds": [e["seed"] for e in es],
                "runs": [e["run"] for e in es], "models": [e["model_sha256"] for e in es],
                # steps of interaction of each seed's run, with the backward passes through
                # the simulator and the wall time (submissions.interaction)
                "steps": [e["steps"] for e in es],
                "interaction": [e["interaction"] for e in es],
                "n_seeds": len(es),
                "enough_seeds": len(es) >= protocol.min_seeds,
                "normalized": scores.tolist(), "iqm": iqm(scores),
                "iqm_ci95": _interval(bootstrap_interval(scores, iqm, protocol.bootstrap,
                                                         protocol.ci, protocol.bootstrap_seed)),
                # what the page shows for an entry under min_seeds: with 2 or 3 seeds the
                # percentile bootstrap is the range of the seeds anyway
                "score_range": _interval((scores.min(), scores.max()) if len(es) > 1 else
                                         (np.nan, np.nan)),
                "mean_return": float(means.mean()), "over_paper": float(means.mean()) / paper,
                "terminated": int(sum(e["terminated"] for e in es)),
                # what each run recorded while it trained (the page's learning curves)
                "curves": [learning_curve(e["path"], metas[e["run"]], e["kind"])
                           for e in es],
                # runs scored with a note (an APG run with no record of its weights)
                "notes": {e["run"]: e["note"] for e in es if e.get("note")}})
        table["tasks"][task] = {"title": TASKS.get(task, {}).get("title", task),
                                "references": refs, "entries": entries}
    table["skipped"] = [{"run": k["run"], "why": _reason(k["why"])} for k in table["skipped"]]
    table["aggregate"] = aggregate(table, protocol)
    table["improvement"] = improvement(table["aggregate"], protocol)
    return table


def aggregate(table: dict, protocol: Protocol) -> list[dict]:
    """The aggregate over the tasks of each (recipe, budget) that has runs on every task of
    ``table`` (``_table``'s, before this is added): the IQM of the normalized scores of its
    runs on all tasks pooled and its percentile interval over stratified resamples (runs
    resampled within each task, keeping each task's count: ``leaderboard_stats``), as
    rliable's ``get_interval_estimates`` with ``aggregate_iqm``. ``enough_seeds``: at least
    ``min_seeds`` runs on every task. Sorted by budget, then recipe."""
    from .leaderboard_stats import pooled_iqm, stratified_bootstrap

    tasks = list(table["tasks"])
    found: dict = {}
    for task in tasks:
        for e in table["tasks"][task]["entries"]:
            found.setdefault((e["budget"], e["recipe"]), {})[task] = e
    out = []
    for (budget, recipe), per_task in sorted(found.items()):
        if set(per_task) != set(tasks):
            continue
        scores = [per_task[t]["normalized"] for t in tasks]
        n = [len(s) for s in scores]
        out.append({
            "recipe": recipe, "recipe_key": per_task[tasks[0]].get("recipe_key"),
            "budget": budget, "tasks": tasks, "n_seeds": n,
            "enough_seeds": min(n) >= protocol.min_seeds, "normalized": scores,
            "iqm": pooled_iqm(scores),
            "iqm_ci95": _interval(stratified_bootstrap(scores, protocol.bootstrap, protocol.ci,
                                                       protocol.bootstrap_seed))})
    return out


def improvement(aggregates: list[dict], protocol: Protocol) -> list[dict]:
    """The probability of improvement between the top entries, per budget: the aggregate of
    the highest IQM among those with ``min_seeds`` runs on every task (``x``) against each
    other such aggregate (``y``): P(X > Y) over the tasks, ties one half, with its interval
    (X's and Y's runs resampled independently within each task) and per task
    (``leaderboard_stats.probability_of_improvement``). A budget with fewer than two such
    aggregates has none."""
    from .leaderboard_stats import improvement_interval, probability_of_improvement

    out = []
    for budget in sorted({a["budget"] for a in aggregates}):
        full = [a for a in aggregates if a["budget"] == budget and a["enough_seeds"]]
        if len(full) < 2:
            continue
        top = max(full, key=lambda a: (a["iqm"], a["recipe"]))
        for other in sorted((a for a in full if a is not top), key=lambda a: -a["iqm"]):
            x, y = top["normalized"], other["normalized"]
            out.append({
                "budget": budget, "x": top["recipe"], "y": other["recipe"],
                "tasks": top["tasks"], "probability": probability_of_improvement(x, y),
                "ci95": _interval(improvement_interval(x, y, protocol.bootstrap, protocol.ci,
                                                       protocol.bootstrap_seed)),
                "per_task": [probability_of_improvement([a], [b])
                             for a, b in zip(x, y, strict=True)]})
    return out


def _ci(ci) -> str:
    lo, hi = ci
    return "-" if lo is None or not np.isfinite(lo) else f"[{lo:.2f}, {hi:.2f}]"


def _interaction_text(runs: list[dict]) -> str:
    """An entry's interaction as the table shows it: the median over its seeds of the steps,
    the backward passes through the simulator and the training's wall time ("-" where a run
    does not record one)."""
    def median(key: str):
        v = [r[key] for r in runs if r.get(key) is not None]
        return None if len(v) < len(runs) or not v else float(np.median(v))

    steps, back, wall = median("env_steps"), median("backward_passes"), median("wall_s")
    if steps is None:
        return "-"
    return (f"{steps:,.0f} steps, " + ("-" if back is None else f"{back:,.0f}")
            + " backward, " + ("-" if wall is None else f"{wall / 60:.1f} min"))


def _score_text(score: float, enough: bool, n: int, ci, spread) -> str:
    """The score cell of an entry (or an aggregate) of ``n`` seeds: bold with its bootstrap
    interval ``ci`` where it has the seeds asked (``enough``); otherwise plain, with the
    range ``spread`` of its scores (what a percentile bootstrap of 2 or 3 seeds is), and so
    labelled."""
    if enough:
        return f"**{score:.2f}** {_ci(ci)}"
    if n < 2 or spread[0] is None:
        return f"{score:.2f} (one seed)"
    return f"{score:.2f} (range of the seeds {_ci(spread)})"


def markdown(table: dict) -> str:
    """The leaderboard as Markdown tables, one per task (the reference rows, then the
    entries by budget), then the aggregate over the tasks and the probability of
    improvement between the top entries (where the table has them: ``aggregate``,
    ``improvement``)."""
    p = table["protocol"]
    lines = [f"Protocol {p['version']}: {p['episodes']} held-out episodes (reset seeds "
             f"{p['seed0']}-{p['seed0'] + p['episodes'] - 1}), score normalized between the "
             f"random policy (0) and the CMA-ES drive (1); IQM over seeds with its "
             f"{p['ci']:.0%} bootstrap interval ({p['bootstrap']} resamples); "
             f"{p['min_seeds']} seeds asked per entry: a row with fewer is in plain type and "
             f"shows the range of its seeds' scores instead of an interval (with 2 or 3 seeds "
             f"a percentile bootstrap is that range); a run is placed at the smallest "
             f"budget its steps of interaction do not exceed "
             f"({_budgets_text(p['budgets'])}).", ""]
    for task, t in table["tasks"].items():
        lines += [f"### {task} ({t['title']})", "",
                  "| agent | budget (steps, at most) | seeds | normalized score, IQM [95% CI] | "
                  "mean return | over the paper's drive | terminated episodes | "
                  "interaction (median of the seeds) |",
                  "|---|---|---|---|---|---|---|---|"]
        for ref in t["references"].values():
            # a search's row: the steps, backward passes and wall time of its search
            steps = _interaction_text([ref["interaction"]]) if ref.get("interaction") else "-"
            lines.append(f"| {ref['label']} | - | - | {ref['normalized']:.2f} | "
                         f"{ref['mean_return']:.3f} {_ci(ref['return_ci95'])} | "
                         f"{ref['over_paper']:.2f} | {ref['terminated']} | {steps} |")
        for e in t["entries"]:
            seeds = f"{e['n_seeds']}" + ("" if e["enough_seeds"] else
                                         f" (of {p['min_seeds']})")
            score = _score_text(e["iqm"], e["enough_seeds"], e["n_seeds"], e["iqm_ci95"],
                                e.get("score_range") or [None, None])
            lines.append(f"| {e['recipe']} | {e['budget']} | {seeds} | {score} | "
                         f"{e['mean_return']:.3f} | "
                         f"{e['over_paper']:.2f} | {e['terminated']} | "
                         f"{_interaction_text(e.get('interaction') or [])} |")
        lines.append("")
    if "aggregate" in table:
        lines += _aggregate_markdown(table)
    if table["skipped"]:
        lines += ["Not on the table: " + "; ".join(f"`{s['run']}` ({s['why']})"
                                                    for s in table["skipped"]), ""]
    notes: dict = {}  # note: runs scored with it (an APG run with no record of its weights)
    for t in table["tasks"].values():
        for e in t["entries"]:
            for run, note in (e.get("notes") or {}).items():
                notes.setdefault(note, []).append(run)
    if notes:
        lines += ["Scored with a note: " + "; ".join(
            f"{', '.join(f'`{r}`' for r in sorted(runs))} ({note})"
            for note, runs in sorted(notes.items())), ""]
    return "\n".join(lines)


def _aggregate_markdown(table: dict) -> list[str]:
    """The sections of the aggregate over the tasks and of the probability of improvement."""
    p = table["protocol"]
    titles = {task: t["title"] for task, t in table["tasks"].items()}
    aggs = table["aggregate"]
    lines = ["### Aggregate over the tasks", "",
             f"Per agent and budget with runs on every task ({', '.join(titles)}): the IQM of "
             f"the normalized scores of all its runs on all the tasks, with its {p['ci']:.0%} "
             f"stratified bootstrap interval ({p['bootstrap']} resamples, the runs resampled "
             f"within each task).", ""]
    if not aggs:
        lines += ["No agent and budget has runs on every task yet.", ""]
    else:
        lines += ["| agent | budget (steps, at most) | seeds per task | "
                  "IQM over the tasks [95% CI] |", "|---|---|---|---|"]
        for a in aggs:
            pooled = [v for s in a["normalized"] for v in s]
            spread = [min(pooled), max(pooled)]
            seeds = ", ".join(map(str, a["n_seeds"])) + (
                "" if a["enough_seeds"] else f" (of {p['min_seeds']})")
            score = _score_text(a["iqm"], a["enough_seeds"], len(pooled), a["iqm_ci95"], spread)
            lines.append(f"| {a['recipe']} | {a['budget']} | {seeds} | {score} |")
        lines.append("")
    lines += ["### Probability of improvement", "",
              f"Per budget, the agent of the highest aggregate IQM among those with "
              f"{p['min_seeds']} seeds or more on every task (X) against each other such agent "
              f"(Y): P(X > Y), the probability that a run of X scores above a run of Y on a "
              f"task (a tie counting one half), averaged over the tasks, with its "
              f"{p['ci']:.0%} bootstrap interval (the runs of X and of Y resampled "
              f"independently within each task).", ""]
    rows = table.get("improvement") or []
    if rows:
        lines += ["| budget (steps, at most) | X | Y | P(X > Y) [95% CI] | per task |",
                  "|---|---|---|---|---|"]
        for r in rows:
            per = "; ".join(f"{titles.get(t, t)}: {v:.2f}"
                            for t, v in zip(r["tasks"], r["per_task"], strict=True))
            lines.append(f"| {r['budget']} | {r['x']} | {r['y']} | {r['probability']:.2f} "
                         f"{_ci(r['ci95'])} | {per} |")
        lines.append("")
    missing = [b for b in p["budgets"] if not any(r["budget"] == b for r in rows)]
    if missing:
        budgets = " and ".join(f"{b:,}" for b in missing)
        lines += [f"At most {budgets} steps: fewer than two agents with {p['min_seeds']} "
                  "seeds on every task, no comparison.", ""]
    return lines


__all__ = ["BOOTSTRAP_RESAMPLES", "BUDGETS", "EVALUATION_VERSION", "EVAL_EPISODES",
           "EVAL_SEED0", "LEADERBOARD_BEGIN", "LEADERBOARD_END", "LEADERBOARD_KIND",
           "LEADERBOARD_MANIFEST", "MAX_REASON_CHARS", "MIN_SEEDS", "PROTOCOL_V1",
           "PROTOCOL_VERSION", "REFERENCES", "SEARCH_REFERENCES", "TASKS", "VARIANT_DRIVES",
           "BatchPolicy", "Protocol", "aggregate", "bootstrap_interval", "build", "check_page",
           "cmaes_drive", "evaluate_run", "fingerprint", "improvement", "inspect_run", "iqm",
           "is_leaderboard_folder", "markdown", "model_identity", "play", "read_run",
           "recipe_of", "reference_ids", "reference_interaction", "reference_policy",
           "reference_returns", "replace_table", "run_names", "run_policy", "search_file",
           "task_of", "variant_references"]
