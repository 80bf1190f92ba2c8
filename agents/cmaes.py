"""CMA-ES search over drive parameters (pycma ask/tell), with bounds, optional restarts, optional
noise handling, parallel evaluation through an evaluator, a checkpoint after every generation
(the pickled strategy and the log of evaluations, written atomically), exact resume, and Ctrl-C
saving before exit.

The objective maps a parameter vector to a dict with ``Q_over_a3omega`` (to maximize; NaN for a
failed evaluation, which scores as ``FAIL_PENALTY``), or with a penalized ``score`` next to it
(a drive over a power budget), which is then maximized instead.

Restarts (``restarts`` is their maximum number; a restart begins when pycma's stopping criteria
fire, from the best point found so far):

- ``restart_mode="ipop"``: the population doubles at each restart (sigma0 unchanged).
- ``restart_mode="bipop"`` (Hansen 2009, BBOB-2009 BI-population CMA-ES): each restart takes the
  regime that has spent fewer evaluations so far (the initial run counts as small, so the first
  restart is large). Large: popsize ``lambda0 * 2**k`` at the k-th large restart, sigma0. Small:
  popsize ``floor(lambda0 * (lambda_large / (2 lambda0))**(U1**2))`` and sigma
  ``sigma0 * 10**(-2 U2)`` with U1, U2 uniform in [0, 1) drawn from a generator seeded by
  (seed, restart index), and at most ``budget_large / (2 popsize)`` iterations (as in pycma).
  ``lambda0`` is ``popsize`` or pycma's default ``4 + floor(3 ln n)``.

Noise handling (``noise_handling=True``, pycma's ``NoiseHandler``, Hansen et al. 2009): each
generation some solutions are re-evaluated; when their ranks change too much the step size is
increased and the number of evaluations averaged per solution is raised (up to
``NOISE_MAXEVALS``), and lowered again when the noise stops mattering. Re-evaluations count in
the budget and the log (``reeval: true``). The env objective is deterministic for a fixed seed,
where noise handling only costs re-evaluations (leave it off); use it when every evaluation starts
from a fresh random perturbation (``DriveObjective(seed=None)``), which makes the objective noisy.

Every random stream (pycma's sampling, the noise handler's choices, BIPOP's draws) is private to
the run and checkpointed, so a resumed run -- also one stopped in the middle of a generation, by
the budget or Ctrl-C -- evaluates the same points as an uninterrupted one (for a deterministic
objective).

The checkpoint is a pickle (pycma's strategy is a Python object), and unpickling runs whatever
code a file names: a resume unpickles ``checkpoint.pkl`` only after a check that reads JSON and
hashes bytes, never a pickle (``check_checkpoint``). Every save writes, after the pickle, its
record ``checkpoint.json`` (``RECORD_FORMAT``: the run's id and options, the evaluation count
and the pickle's SHA-256 and size); a resume takes a regular file below
``MAX_CHECKPOINT_BYTES`` whose SHA-256 is the record's, written by a run of the same options,
and (``agents.drive_search``) in a folder that the run marked (``solvers.io.RUN_MARKER`` of
kind cmaes). A pickle without its record, or with another one's, is refused unread. The record
tells the run's own checkpoint from a damaged, truncated or foreign one; it is no signature:
resume only folders you wrote.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import stat
import time
from collections.abc import Callable

import numpy as np

from solvers.io import (
    UnsafeFileError,
    read_regular_file,
    user_interrupts,
    write_atomic,
    write_json_atomic,
)

__all__ = ["CHECKPOINT", "CHECKPOINT_RECORD", "CMAESRun", "CMAES_MANIFEST", "CheckpointError",
           "FAIL_PENALTY", "MAGIC", "MAX_CHECKPOINT_BYTES", "NOISE_MAXEVALS", "RECORD_FORMAT",
           "RESTART_MODES", "check_checkpoint", "check_new_run", "is_cmaes_folder",
           "load_checkpoint", "load_drive", "load_reported_drive", "record_reported_drive"]

MAGIC = "micropump-cmaes-checkpoint-v1"
CHECKPOINT = "checkpoint.pkl"
CHECKPOINT_RECORD = "checkpoint.json"  # the record of checkpoint.pkl, written after it
RECORD_FORMAT = "micropump-cmaes-checkpoint-record-v1"
# a checkpoint above this is refused unread: it holds the strategy (a covariance of dim^2
# numbers) and the log (~0.5 kB an evaluation): 10**5 evaluations of 43 parameters ~ 60 MB
MAX_CHECKPOINT_BYTES = 512 * 2**20
FAIL_PENALTY = 1e3  # the value pycma minimizes for a failed evaluation (NaN flux)
RESTART_MODES = ("ipop", "bipop")
NOISE_MAXEVALS = 30  # most evaluations averaged per solution under noise handling


class CheckpointError(ValueError):
    """An unreadable, foreign or mismatched checkpoint."""


class _BudgetExhaustedError(Exception):
    """The evaluation budget ran out in the middle of a generation."""


def _record_path(path: str) -> str:
    return os.path.join(os.path.dirname(path), CHECKPOINT_RECORD)


def _json_value(v):
    """``v`` as JSON makes it (numpy numbers as Python's, tuples as lists): a run's options
    compare equal to their record."""
    return json.loads(json.dumps(v, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def check_checkpoint(path: str, config: dict | None = None) -> dict:
    """The record of the checkpoint ``path`` after the check that decides whether it may be
    unpickled, which reads JSON and hashes bytes only: its record (``CHECKPOINT_RECORD``
    beside it, ``RECORD_FORMAT``) parses; the checkpoint is a regular file (not a link, a
    device or a pipe) below ``MAX_CHECKPOINT_BYTES`` whose size and SHA-256 are the record's;
    with ``config``, the record's options are those (``budget`` apart). CheckpointError naming
    the first failure: a pickle without its record, or with another one's, is never read."""
    rpath = _record_path(path)
    try:
        rst = os.lstat(rpath)
    except FileNotFoundError:
        if not os.path.lexists(path):
            raise CheckpointError(f"checkpoint {path!r}: no such file") from None
        raise CheckpointError(f"checkpoint {path!r}: no record {CHECKPOINT_RECORD} beside it "
                              "(a checkpoint is unpickled only with the record its run wrote "
                              "after it; refused unread)") from None
    if not stat.S_ISREG(rst.st_mode) or rst.st_size > 2**20:
        raise CheckpointError(f"checkpoint record {rpath!r}: not a regular file of a record")
    try:
        with open(rpath, "rb") as f:
            record = json.loads(f.read(2**20))
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"checkpoint record {rpath!r}: unreadable "
                              f"({type(exc).__name__})") from None
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT or not (
            isinstance(record.get("sha256"), str) and isinstance(record.get("bytes"), int)
            and isinstance(record.get("run_id"), str)
            and isinstance(record.get("config"), dict)):
        raise CheckpointError(f"checkpoint record {rpath!r}: not a record of a micropump "
                              f"CMA-ES checkpoint ({RECORD_FORMAT})")
    if config is not None:
        mine = {k: v for k, v in _json_value(config).items() if k != "budget"}
        theirs = {k: v for k, v in record["config"].items() if k != "budget"}
        if mine != theirs:
            raise CheckpointError(f"checkpoint {path!r} was written by a different "
                                  f"run: {theirs} != {mine}")
    _checked_bytes(path, record)
    return record


def _checked_bytes(path: str, record: dict) -> bytes:
    """The bytes of the checkpoint ``path``: a regular file (``solvers.io.read_regular_file``:
    no link, device or pipe, read up to ``MAX_CHECKPOINT_BYTES`` only) of the record's size and
    SHA-256; else CheckpointError, the pickle unread."""
    if not os.path.lexists(path):
        raise CheckpointError(f"checkpoint {path!r}: no such file")
    try:
        data = read_regular_file(path, MAX_CHECKPOINT_BYTES)
    except UnsafeFileError as exc:
        raise CheckpointError(f"checkpoint {exc}; refused unread") from None
    if len(data) != record["bytes"]:
        raise CheckpointError(f"checkpoint {path!r}: {len(data)} bytes, its record says "
                              f"{record['bytes']}; refused unread")
    if hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise CheckpointError(f"checkpoint {path!r}: not the file its record "
                              f"{CHECKPOINT_RECORD} names (its SHA-256 differs: damaged or "
                              "replaced); refused unread")
    return data


def load_checkpoint(path: str, config: dict | None = None) -> dict:
    """The state of the CMA-ES checkpoint ``path``, unpickled only after ``check_checkpoint``
    (``config``: the options the run must have been written with) passed on the very bytes
    that are then unpickled. CheckpointError for a refused or damaged checkpoint."""
    record = check_checkpoint(path, config)
    data = _checked_bytes(path, record)  # the bytes unpickled are the bytes checked
    try:
        state = pickle.loads(data)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path!r}: unreadable ({type(exc).__name__})") from exc
    if not isinstance(state, dict) or state.get("magic") != MAGIC:
        raise CheckpointError(f"checkpoint {path!r}: not a micropump CMA-ES checkpoint")
    _check_state(state, path)
    if state.get("run_id") != record["run_id"]:
        raise CheckpointError(f"checkpoint {path!r}: not the run of its record (run id)")
    return state


# what a checkpoint holds beside its magic, with the types a resume relies on
_STATE_TYPES = {"config": dict, "es": bytes, "noise": (bytes, type(None)), "restart": int,
                "restart_state": dict, "complete": int, "log": list}


def _check_state(state: dict, path: str) -> None:
    """CheckpointError unless ``state`` has every entry a resume reads, of its type, with a
    strategy (and noise handler) that unpickles and a log of evaluation records."""
    for key, typ in _STATE_TYPES.items():
        if not isinstance(state.get(key), typ) or isinstance(state.get(key), bool):
            raise CheckpointError(f"checkpoint {path!r}: damaged (entry {key!r} is missing or "
                                  "of the wrong type)")
    if not 0 <= state["complete"] <= len(state["log"]) or not all(
            isinstance(e, dict) and isinstance(e.get("x"), list) and "score" in e
            for e in state["log"]):
        raise CheckpointError(f"checkpoint {path!r}: damaged (log of evaluations)")
    for key in ("es", "noise"):
        if state[key] is not None:
            try:
                pickle.loads(state[key])
            except Exception as exc:
                raise CheckpointError(f"checkpoint {path!r}: damaged (entry {key!r}: "
                                      f"{type(exc).__name__})") from None


CMAES_MANIFEST = (CHECKPOINT, CHECKPOINT_RECORD, "log.json", "best.json", "convergence.png",
                  "best_vs_baseline.png")  # what a CMA-ES run writes into its folder


def is_cmaes_folder(out: str) -> bool:
    """True for a folder with a CMA-ES checkpoint of this package and its record, the
    checkpoint of the recorded SHA-256 (``check_checkpoint``: JSON and a hash, nothing
    unpickled)."""
    try:
        check_checkpoint(os.path.join(out, CHECKPOINT))
    except CheckpointError:
        return False
    return True


def check_new_run(out: str) -> None:
    """FileExistsError unless ``out`` is free for a new run (no checkpoint, no result)."""
    if (os.path.exists(os.path.join(out, "checkpoint.pkl"))
            or os.path.exists(os.path.join(out, "best.json"))):
        raise FileExistsError(f"{out!r} already holds a CMA-ES run: use resume= "
                              "to continue it or another out=")


def _fitness(score: float) -> float:
    """The value pycma minimizes for a score."""
    return -score if np.isfinite(score) else FAIL_PENALTY


def _score_key(r: dict) -> float:
    return r["score"] if np.isfinite(r["score"]) else -np.inf


def record_reported_drive(out: str, x, result: dict, search: dict | None = None) -> None:
    """Add the drive a caller reports (e.g. the search mean under noise, re-evaluated) to
    ``best.json`` as ``reported_x`` with its evaluation, so that later tools confirm that one;
    ``search`` (``env``, ``K``, ``space``: the space the drive's coordinates live in) is kept
    beside it, so that later tools rebuild the drive without being told its space."""
    path = os.path.join(out, "best.json")
    with open(path) as f:
        best = json.load(f)
    best["reported_x"] = [float(v) for v in x]
    best["reported_evaluation"] = {k: v for k, v in result.items() if k != "reason"}
    if search is not None:
        best["search"] = dict(search)
    write_atomic(path, json.dumps(best, indent=1).encode())


def load_reported_drive(path: str, option: str = "path") -> np.ndarray:
    """The drive a search reports in its ``best.json``: ``reported_x`` (the re-evaluated
    drive, e.g. the search mean under noise), else ``best_x``. A ValueError naming ``option``
    and the file if it is missing, not JSON, not an object, or holds no finite drive."""
    return _read_best(path, option)[1]


def _read_best(path: str, option: str) -> tuple[dict, np.ndarray]:
    """(the object of a ``best.json``, its reported drive), checked."""
    if not os.path.isfile(path):
        raise ValueError(f"{option}={path}: no such file (a best.json of micropump optimize)")
    what = f"{option}={path}: not a best.json of micropump optimize"
    try:
        with open(path) as f:
            best = json.load(f)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{what} ({type(exc).__name__}: {exc})") from None
    if not isinstance(best, dict):
        raise ValueError(f"{what} (a JSON {type(best).__name__}, not an object)")
    if "reported_x" not in best and "best_x" not in best:
        raise ValueError(f"{what} (no reported_x or best_x)")
    try:
        x = np.asarray(best.get("reported_x", best.get("best_x")), dtype=float)
    except (TypeError, ValueError):
        x = np.array([np.nan])
    if x.ndim != 1 or x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError(f"{what} (its drive is not a list of finite numbers)")
    search = best.get("search")
    if search is not None and not isinstance(search, dict):
        raise ValueError(f"{what} (its search record is not an object)")
    return best, x


def load_drive(path: str, env_id: str, env_kwargs: dict | None = None, K: int | None = None,
               space: str | None = None, option: str = "drive"):
    """(drive, parameters) of the CMA-ES ``best.json`` at ``path`` for ``env_id``: the drive
    space is the one the file records (``search``: K, space), else K = 3 travelling wave (the
    shipped peristaltic searches); ``K``/``space`` override it. A ValueError naming
    ``option`` if the file is missing, unreadable or of another size."""
    from .evaluators import DriveObjective

    best, x = _read_best(path, option)
    search = best.get("search") or {}
    try:
        K = int(search.get("K", 3)) if K is None else K
    except (TypeError, ValueError):
        raise ValueError(f"{option}={path}: its search record's K ({search.get('K')!r}) is "
                         "not an integer") from None
    space = str(search.get("space", "wave")) if space is None else space
    drive = DriveObjective(env_id, env_kwargs or {}, K=K, space=space).drive()
    if x.shape != (drive.dim,):
        raise ValueError(f"{option}={path}: {x.size} parameters, the {space} space with "
                         f"K = {K} has {drive.dim}")
    return drive, x


class _NoiseTreatment:
    """A ``cma.NoiseHandler`` whose random choices (which solutions to re-evaluate) come from its
    own stream instead of numpy's global one, so that it pickles with its state."""

    def __init__(self, nh, seed) -> None:
        self.nh, self.rng = nh, np.random.RandomState(seed)

    @property
    def evaluations(self) -> int:
        return max(1, int(self.nh.evaluations))

    def __call__(self, X, fit, func, ask) -> float:
        nh, rng, indices = self.nh, self.rng, type(self.nh).indices

        def own_indices(f):
            outer = np.random.get_state()
            np.random.set_state(rng.get_state())
            try:
                return indices(nh, f)
            finally:
                rng.set_state(np.random.get_state())
                np.random.set_state(outer)

        nh.indices = own_indices  # shadows the method for this call only
        try:
            return float(nh(X, fit, func, ask))
        finally:
            del nh.indices


class CMAESRun:
    """One CMA-ES search; ``run`` writes ``checkpoint.pkl``, ``log.json`` and ``best.json``
    into ``out``."""

    def __init__(self, objective: Callable, x0: np.ndarray, sigma0: float,
                 bounds: tuple[np.ndarray, np.ndarray], budget: int, out: str, seed: int = 1,
                 popsize: int | None = None, restarts: int = 0, config: dict | None = None,
                 restart_mode: str = "ipop", noise_handling: bool = False,
                 stds: np.ndarray | None = None) -> None:
        """``stds``: per-parameter scale of the search steps (pycma's ``CMA_stds``; the step
        of parameter i is sigma * stds[i])."""
        if int(budget) != budget or budget <= 0:
            raise ValueError(f"budget={budget!r}: must be a positive number of evaluations")
        if not (sigma0 > 0 and math.isfinite(sigma0)):
            raise ValueError(f"sigma0={sigma0!r}: must be > 0")
        if popsize is not None and (isinstance(popsize, bool) or int(popsize) != popsize
                                    or popsize < 2):
            raise ValueError(f"popsize={popsize!r}: must be an integer >= 2")
        if isinstance(restarts, bool) or int(restarts) != restarts or restarts < 0:
            raise ValueError(f"restarts={restarts!r}: must be an integer >= 0")
        if restart_mode not in RESTART_MODES:
            raise ValueError(f"restart_mode={restart_mode!r}: must be one of "
                             f"{', '.join(map(repr, RESTART_MODES))}")
        self.objective, self.x0 = objective, np.asarray(x0, dtype=float)
        self.sigma0, self.bounds = float(sigma0), bounds
        self.budget, self.out, self.seed = int(budget), out, int(seed)
        self.popsize, self.restarts = popsize, int(restarts)
        self.restart_mode, self.noise_handling = restart_mode, bool(noise_handling)
        self.stds = None if stds is None else [float(v) for v in np.asarray(stds, dtype=float)]
        if self.stds is not None and (len(self.stds) != self.x0.size
                                      or not all(v > 0 for v in self.stds)):
            raise ValueError(f"stds: need {self.x0.size} positive values, got {self.stds}")
        self.lambda0 = int(popsize) if popsize else 4 + int(3 * np.log(self.x0.size))
        self.config = {"budget": self.budget, "sigma0": self.sigma0, "seed": self.seed,
                       "dim": int(self.x0.size), "popsize": popsize, "restarts": self.restarts,
                       "restart_mode": restart_mode, "noise_handling": self.noise_handling,
                       **({"stds": self.stds} if self.stds is not None else {}),
                       **(config or {})}
        self.ckpt = os.path.join(out, CHECKPOINT)
        self.run_id: str | None = None  # drawn by a new run, read back by a resume
        self._pending: list = []
        self._encoded: list = []  # log entries as JSON text, see _save
        self._bar = None

    # -- restarts ---------------------------------------------------------------------------

    def _initial_state(self) -> dict:
        return {"regime": "initial", "popsize": self.lambda0, "sigma": self.sigma0,
                "maxiter": None, "n_large": 0, "lambda_large": self.lambda0,
                "budget_large": 0, "budget_small": 0}

    def _plan_restart(self, restart: int, rs: dict) -> dict:
        """The regime, popsize, sigma and iteration limit of restart number ``restart``."""
        rs = dict(rs)
        if (self.restart_mode == "ipop" or rs["n_large"] == 0
                or rs["budget_large"] <= rs["budget_small"]):
            rs["n_large"] += 1
            lam = self.lambda0 * 2 ** rs["n_large"]
            rs.update(regime="large", popsize=lam, sigma=self.sigma0, maxiter=None,
                      lambda_large=lam)
            return rs
        u_pop, u_sigma = np.random.default_rng([self.seed % 2**63, restart]).random(2)
        lam = int(math.floor(self.lambda0 * (0.5 * rs["lambda_large"] / self.lambda0)
                             ** (u_pop**2)))
        n = self.x0.size
        maxiter0 = 100 + 150 * (n + 3) ** 2 / lam**0.5  # pycma's default
        rs.update(regime="small", popsize=lam, sigma=self.sigma0 * 10 ** (-2 * u_sigma),
                  maxiter=max(1.0, min(maxiter0, 0.5 * rs["budget_large"] / lam)))
        return rs

    def _new_es(self, restart: int, x0: np.ndarray, rs: dict):
        import cma

        # a private random stream (pycma would seed and draw from numpy's global one), with the
        # numbers pycma's option seed=seed + 1000 * restart would give
        opts = {"bounds": [list(self.bounds[0]), list(self.bounds[1])], "seed": np.nan,
                "randn": np.random.RandomState(self.seed + 1000 * restart).randn,
                "verbose": -9}
        if self.stds is not None:
            opts["CMA_stds"] = list(self.stds)
        if self.popsize or restart:
            opts["popsize"] = int(rs["popsize"])
        if rs.get("maxiter"):
            opts["maxiter"] = rs["maxiter"]
        return cma.CMAEvolutionStrategy(list(x0), rs["sigma"], opts)

    def _new_noise(self, es, restart: int) -> _NoiseTreatment:
        import cma

        nh = cma.NoiseHandler(es.N, maxevals=[1, 1, NOISE_MAXEVALS], aggregate=np.mean,
                              parallel=True)
        return _NoiseTreatment(nh, [self.seed % 2**32, restart, 1])

    # -- checkpoint -------------------------------------------------------------------------

    @staticmethod
    def _snapshot(es, noise, log: list, restart: int, rs: dict) -> dict:
        """The state at a generation boundary, which a resume starts from. The strategy is
        pickled directly, not by ``es.pickle_dumps()``: that one's bare ``except`` turns a
        KeyboardInterrupt arriving during the pickling into an AttributeError (the ask/tell
        loop never sets the objective function it works around)."""
        return {"es": pickle.dumps(es), "noise": pickle.dumps(noise) if noise else None,
                "restart": restart, "restart_state": dict(rs), "complete": len(log)}

    def _save(self, snap: dict, log: list) -> None:
        state = {"magic": MAGIC, "run_id": self.run_id, "config": self.config, **snap,
                 "log": log}
        data = pickle.dumps(state)
        write_atomic(self.ckpt, data)
        # the record after the pickle: a record never names bytes that are not on disk (a
        # stop between the two leaves a pickle its record refuses, never one it vouches for)
        write_json_atomic(_record_path(self.ckpt), {
            "format": RECORD_FORMAT, "checkpoint": CHECKPOINT, "run_id": self.run_id,
            "evaluations": len(log), "complete": int(snap["complete"]),
            "config": _json_value(self.config), "bytes": len(data),
            "sha256": hashlib.sha256(data).hexdigest()})
        # one evaluation a line, each encoded once: the log only grows during a run
        enc = self._encoded
        enc += [json.dumps(e) for e in log[len(enc):]]
        text = "[\n" + ",\n".join(enc[: len(log)]) + "\n]\n"
        write_atomic(os.path.join(self.out, "log.json"), text.encode())

    # -- evaluation -------------------------------------------------------------------------

    def _evaluate(self, evaluator, xs: list, log: list, fields: dict) -> list:
        """Evaluate ``xs`` (in one ``evaluator.map``; the noise handler calls this once per
        re-evaluated solution), log them and return pycma's values.
        Evaluations logged after the checkpoint a resume started from are replayed from the
        log; raises ``_BudgetExhaustedError`` after evaluating what the budget leaves room for."""
        xs = [np.asarray(x, dtype=float) for x in xs]
        fits, i = [], 0
        while i < len(xs) and self._pending and len(log) < self.budget:
            e = self._pending.pop(0)
            if e["x"] != [float(v) for v in xs[i]]:
                raise CheckpointError(f"checkpoint {self.ckpt!r}: the resumed run asked "
                                      "other points than the logged ones (were the bounds or "
                                      "the package versions changed?)")
            log.append(e)
            fits.append(_fitness(e["score"]))
            i += 1
        todo = xs[i:][: max(0, self.budget - len(log))]
        if todo:
            with user_interrupts():
                res = evaluator.map(self.objective, todo)
            fits += [_fitness(s) for s in self._log(log, todo, res, fields)]
        key = "budget_large" if fields["regime"] == "large" else "budget_small"
        self._rs[key] += i + len(todo)
        if self._bar is not None:
            self._bar.update(i + len(todo))
        if i + len(todo) < len(xs):
            raise _BudgetExhaustedError
        return fits

    def _generation(self, evaluator, es, noise, log: list, restart: int) -> None:
        """Ask, evaluate (averaging repeats under noise handling), tell, treat noise."""
        rs = self._rs
        fields = {"generation": int(es.countiter), "restart": restart, "regime": rs["regime"],
                  "popsize": int(es.popsize)}
        X = es.ask()
        reps = noise.evaluations if noise else 1
        if noise:
            fields["reeval"] = False
        fits = self._evaluate(evaluator, [x for x in X for _ in range(reps)], log, fields)
        fit = [float(np.mean(fits[k * reps:(k + 1) * reps])) for k in range(len(X))]
        es.tell(X, fit)
        if noise:
            refields = {**fields, "reeval": True}
            es.sigma *= noise(X, fit, lambda xs: self._evaluate(evaluator, xs, log, refields),
                              es.ask)
            es.countevals += noise.nh.evaluations_just_done

    def run(self, evaluator, resume: bool = False, progress: bool = True) -> dict:
        """Search until the budget is spent or the strategy (and its restarts) stop; writes
        the checkpoint and log after every generation and ``best.json`` at the end. With
        ``resume``, continues the run in ``out`` exactly where its checkpoint left it."""
        es, noise, log, restart, snap = self._resume() if resume else self._start()
        self._bar, self._encoded = None, []
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=self.budget, initial=len(log), desc="CMA-ES evaluations")
        try:
            es, restart, snap = self._loop(evaluator, es, noise, log, restart, snap)
        except KeyboardInterrupt:
            self._save(self._last_snap, log + self._pending)
            raise
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
        log += self._pending  # logged evaluations a short resume did not get to
        self._pending = []
        self._save(snap, log)
        best = max(log, key=_score_key)
        from micropump_env.provenance import run_provenance

        result = {"best_x": best["x"], "best_score": best["score"], "evaluations": len(log),
                  "restarts_used": restart, "generations": int(max(r["generation"] for r in log)
                                                               + 1),
                  "mean_x": [float(v) for v in es.result.xfavorite],
                  "provenance": run_provenance(self.config.get("env"),
                                               self.config.get("env_kwargs"))}
        write_atomic(os.path.join(self.out, "best.json"), json.dumps(result, indent=1).encode())
        return result

    def _start(self) -> tuple:
        """A new run into an output folder that holds none."""
        import uuid

        check_new_run(self.out)
        os.makedirs(self.out, exist_ok=True)
        self.run_id = uuid.uuid4().hex
        log, restart, self._pending, self._rs = [], 0, [], self._initial_state()
        es = self._new_es(0, self.x0, self._rs)
        noise = self._new_noise(es, 0) if self.noise_handling else None
        return es, noise, log, restart, self._snapshot(es, noise, log, restart, self._rs)

    def _resume(self) -> tuple:
        """The state of the checkpoint in ``out``, refused unless written by the same run
        (decided from its record before it is unpickled: ``load_checkpoint``)."""
        state = load_checkpoint(self.ckpt, self.config)
        mine = {k: v for k, v in _json_value(self.config).items() if k != "budget"}
        theirs = {k: v for k, v in _json_value(state["config"]).items() if k != "budget"}
        if mine != theirs:  # the record said so; the pickle must agree with its record
            raise CheckpointError(f"checkpoint {self.ckpt!r} was written by a different "
                                  f"run: {theirs} != {mine}")
        self.run_id = state["run_id"]
        es = pickle.loads(state["es"])
        log, restart, complete = state["log"], state["restart"], state["complete"]
        log, self._pending = log[:complete], log[complete:]
        self._rs = dict(state["restart_state"])
        noise = pickle.loads(state["noise"]) if state["noise"] else None
        snap = {k: state[k] for k in ("es", "noise", "restart")}
        snap.update(restart_state=dict(self._rs), complete=complete)
        self.config = {**{k: v for k, v in state["config"].items() if k != "budget"},
                       "budget": self.budget}
        return es, noise, log, restart, snap

    def _loop(self, evaluator, es, noise, log: list, restart: int, snap: dict) -> tuple:
        """Generations (and restarts) until the budget is spent or the last restart stops;
        returns the final strategy, restart index and snapshot."""
        self._last_snap = snap
        while len(log) < self.budget:
            if es.stop():
                if restart >= self.restarts:
                    break
                restart += 1
                self._rs = self._plan_restart(restart, self._rs)
                best = max(log, key=_score_key)["x"] if log else self.x0
                es = self._new_es(restart, np.asarray(best), self._rs)
                noise = self._new_noise(es, restart) if self.noise_handling else None
            try:
                self._generation(evaluator, es, noise, log, restart)
            except _BudgetExhaustedError:  # last, partial generation: evaluated, not told
                break
            snap = self._snapshot(es, noise, log, restart, self._rs)
            self._last_snap = snap
            self._save(snap, log)
        return es, restart, snap

    @staticmethod
    def _log(log: list, X, res: list, fields: dict) -> list:
        scores = []
        for x, r in zip(X, res):
            # a penalized "score" (e.g. over a power budget) ranks in place of the flux
            key = "score" if isinstance(r, dict) and "score" in r else "Q_over_a3omega"
            s = float(r[key]) if isinstance(r, dict) else float(r)
            scores.append(s)
            log.append({"x": [float(v) for v in x], "score": s, **fields, "time": time.time(),
                        **({k: v for k, v in r.items() if k not in ("score", "Q_over_a3omega")
                            or (key == "score" and k == "Q_over_a3omega")}
                           if isinstance(r, dict) else {})})
        return scores
