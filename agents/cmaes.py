"""CMA-ES search over drive parameters (pycma ask/tell), with bounds, optional IPOP restarts
(population doubled at each restart), parallel evaluation through an evaluator, a checkpoint
after every generation (the pickled strategy and the log of evaluations, written atomically),
exact resume, and Ctrl-C saving before exit.

The objective maps a parameter vector to a dict with ``Q_over_a3omega`` (to maximize; NaN for a
failed evaluation, which scores as ``FAIL_PENALTY``). The env objective is deterministic (fixed
seed), so no noise handling is applied; repeated evaluations can be asked with ``repeats``.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
import time
from collections.abc import Callable

import numpy as np

MAGIC = "micropump-cmaes-checkpoint-v1"
FAIL_PENALTY = 1e3


class CheckpointError(ValueError):
    """An unreadable, foreign or mismatched checkpoint."""


def _atomic_write(path: str, data: bytes) -> None:
    d = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    try:
        with open(path, "rb") as f:
            state = pickle.load(f)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path!r}: no such file") from None
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path!r}: unreadable ({type(exc).__name__})") from exc
    if not isinstance(state, dict) or state.get("magic") != MAGIC:
        raise CheckpointError(f"checkpoint {path!r}: not a micropump CMA-ES checkpoint")
    return state


class CMAESRun:
    """One CMA-ES search; ``run`` writes ``checkpoint.pkl``, ``log.json`` and ``best.json``
    into ``out``."""

    def __init__(self, objective: Callable, x0: np.ndarray, sigma0: float,
                 bounds: tuple[np.ndarray, np.ndarray], budget: int, out: str, seed: int = 1,
                 popsize: int | None = None, restarts: int = 0, config: dict | None = None
                 ) -> None:
        if int(budget) != budget or budget <= 0:
            raise ValueError(f"budget={budget!r}: must be a positive number of evaluations")
        if not (sigma0 > 0):
            raise ValueError(f"sigma0={sigma0!r}: must be > 0")
        self.objective, self.x0 = objective, np.asarray(x0, dtype=float)
        self.sigma0, self.bounds = float(sigma0), bounds
        self.budget, self.out, self.seed = int(budget), out, int(seed)
        self.popsize, self.restarts = popsize, int(restarts)
        self.config = {"budget": self.budget, "sigma0": self.sigma0, "seed": self.seed,
                       "dim": int(self.x0.size), "popsize": popsize, "restarts": self.restarts,
                       **(config or {})}
        self.ckpt = os.path.join(out, "checkpoint.pkl")

    def _new_es(self, restart: int, x0: np.ndarray):
        import cma

        opts = {"bounds": [list(self.bounds[0]), list(self.bounds[1])],
                "seed": self.seed + 1000 * restart, "verbose": -9}
        if self.popsize or restart:
            base = self.popsize or 4 + int(3 * np.log(self.x0.size))
            opts["popsize"] = int(base * 2**restart)
        return cma.CMAEvolutionStrategy(list(x0), self.sigma0, opts)

    def _save(self, es, log: list, restart: int) -> None:
        state = {"magic": MAGIC, "config": self.config, "es": es.pickle_dumps(), "log": log,
                 "restart": restart}
        _atomic_write(self.ckpt, pickle.dumps(state))
        _atomic_write(os.path.join(self.out, "log.json"), json.dumps(log, indent=1).encode())

    def run(self, evaluator, resume: bool = False, progress: bool = True) -> dict:
        if resume:
            state = load_checkpoint(self.ckpt)
            mine = {k: v for k, v in self.config.items() if k != "budget"}
            theirs = {k: v for k, v in state["config"].items() if k != "budget"}
            if mine != theirs:
                raise CheckpointError(f"checkpoint {self.ckpt!r} was written by a different "
                                      f"run: {theirs} != {mine}")
            es = pickle.loads(state["es"])
            log, restart = state["log"], state["restart"]
            self.config = {**state["config"], "budget": self.budget}
        else:
            if os.path.exists(self.ckpt) or os.path.exists(os.path.join(self.out, "best.json")):
                raise FileExistsError(f"{self.out!r} already holds a CMA-ES run: use --resume "
                                      "to continue it or another --out")
            os.makedirs(self.out, exist_ok=True)
            es, log, restart = self._new_es(0, self.x0), [], 0
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=self.budget, initial=len(log), desc="CMA-ES evaluations")
        try:
            while len(log) < self.budget:
                if es.stop():
                    if restart >= self.restarts:
                        break
                    restart += 1
                    best = max(log, key=lambda r: r["score"])["x"] if log else self.x0
                    es = self._new_es(restart, np.asarray(best))
                X = es.ask()
                X = X[: max(1, min(len(X), self.budget - len(log)))]
                if len(X) < es.popsize:  # last, partial generation: evaluate, do not tell
                    res = evaluator.map(self.objective, [np.asarray(x) for x in X])
                    self._log(log, X, res, es, restart)
                    if bar is not None:
                        bar.update(len(X))
                    break
                res = evaluator.map(self.objective, [np.asarray(x) for x in X])
                scores = self._log(log, X, res, es, restart)
                es.tell(X, [-s if np.isfinite(s) else FAIL_PENALTY for s in scores])
                self._save(es, log, restart)
                if bar is not None:
                    bar.update(len(X))
        except KeyboardInterrupt:
            self._save(es, log, restart)
            raise
        finally:
            if bar is not None:
                bar.close()
        self._save(es, log, restart)
        best = max(log, key=lambda r: r["score"] if np.isfinite(r["score"]) else -np.inf)
        result = {"best_x": best["x"], "best_score": best["score"], "evaluations": len(log),
                  "restarts_used": restart, "generations": int(max(r["generation"] for r in log)
                                                               + 1)}
        _atomic_write(os.path.join(self.out, "best.json"), json.dumps(result, indent=1).encode())
        return result

    @staticmethod
    def _log(log: list, X, res: list, es, restart: int) -> list:
        scores = []
        for x, r in zip(X, res):
            s = float(r["Q_over_a3omega"]) if isinstance(r, dict) else float(r)
            scores.append(s)
            log.append({"x": [float(v) for v in x], "score": s, "generation": int(es.countiter),
                        "restart": restart, "time": time.time(),
                        **({k: v for k, v in r.items() if k != "Q_over_a3omega"}
                           if isinstance(r, dict) else {})})
        return scores
