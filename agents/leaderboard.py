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
RUN... --out DIR``): DIR/leaderboard.json (every number), DIR/leaderboard.md (the table) and
DIR/evaluations/ (each run's and each reference's evaluation, reused while the model file, the
drive and the protocol are unchanged, so the table regenerates identically without replaying).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np

from solvers.io import sha256_file, write_atomic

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
    """The meta.json of a training folder (``micropump train``, SB3 or RLlib), checked."""
    try:
        with open(os.path.join(path, "meta.json")) as f:
            meta = json.load(f)
    except (OSError, ValueError) as exc:
        raise ValueError(f"run {path!r}: no readable meta.json ({type(exc).__name__}); "
                         "expected a folder of `micropump train`") from None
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


def fingerprint(files: list[str]) -> str:
    """SHA-256 over the contents of ``files`` (a model and its statistics)."""
    h = hashlib.sha256()
    for f in files:
        h.update(sha256_file(f).encode())
    return h.hexdigest()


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
    normalization, or an RLlib module."""
    if meta.get("backend") == "rllib":
        from .rllib import load_policy

        one = load_policy(path)
        return BatchPolicy(lambda obs: np.stack([one(o) for o in obs]))
    import pickle

    from stable_baselines3 import PPO, SAC

    model = {"ppo": PPO, "sac": SAC}[meta["algo"]].load(os.path.join(path, "model.zip"),
                                                        device="cpu")
    with open(os.path.join(path, "vecnormalize.pkl"), "rb") as f:
        stats = pickle.load(f)  # a VecNormalize: its observation statistics

    def act(obs: np.ndarray) -> np.ndarray:
        a, _ = model.predict(stats.normalize_obs(obs), deterministic=True)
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
    try:
        with open(path) as f:
            old = json.load(f)
        if old.get("key") == key:
            return old
    except (OSError, ValueError):
        pass
    out = {"key": key, **compute()}
    write_atomic(path, _json(out))
    return out


def _json(obj) -> str:
    return json.dumps(obj, indent=1, sort_keys=True) + "\n"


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


def evaluate_run(path: str, protocol: Protocol, cache: str) -> dict:
    """A training folder on its task's held-out episodes (or the reason it is not on the
    leaderboard: ``skipped``)."""
    meta = read_run(path)
    name = os.path.basename(os.path.normpath(path))
    base = {"run": name, "path": path, "algo": meta["algo"],
            "backend": meta.get("backend", "sb3"), "seed": meta.get("seed"),
            "steps": int(meta.get("steps_done", 0)), "recipe": recipe_of(meta)}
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
    key = {"protocol": protocol.record(), "task": task,
           "model": fingerprint(_model_files(path, meta))}
    res = _cached(os.path.join(cache, f"run_{name}.json"), key,
                  lambda: play(task, lambda v: run_policy(path, meta), protocol))
    return {**base, "task": task, "returns": res["returns"], "terminated": res["terminated"]}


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
def build(runs: list[str], out: str, protocol: Protocol | None = None,
          progress: bool = False) -> dict:
    """Score the training folders ``runs`` and write the table into ``out``
    (leaderboard.json, leaderboard.md, evaluations/). Returns the table."""
    from tqdm import tqdm

    protocol = protocol or Protocol()
    cache = os.path.join(out, "evaluations")
    evals = [evaluate_run(r, protocol, cache) for r in tqdm(runs, desc="runs",
                                                              disable=not progress)]
    tasks = sorted({e["task"] for e in evals if "skipped" not in e} | set(TASKS))
    table = {"protocol": protocol.record(), "tasks": {}, "skipped": [
        {"run": e["run"], "why": e["skipped"]} for e in evals if "skipped" in e]}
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
                          "return_ci95": ci, "normalized": norm(float(R.mean())),
                          "over_paper": float(R.mean()) / paper,
                          "terminated": ref[name]["terminated"]}
        rows = {}
        for e in (e for e in evals if e.get("task") == task and "skipped" not in e):
            k = (e["recipe"]["key"], e["steps"])
            rows.setdefault(k, []).append(e)
        entries = []
        for (_, steps), es in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[1][0]["recipe"]
                                                                  ["label"])):
            kept, seen = [], {}
            for e in sorted(es, key=lambda e: e["run"]):  # one run a seed: a copy counts once
                if e["seed"] is not None and e["seed"] in seen:
                    table["skipped"].append({"run": e["run"], "why": (
                        f"seed {e['seed']} of its entry is on the table already "
                        f"({seen[e['seed']]}): one run a seed")})
                    continue
                seen[e["seed"]] = e["run"]
                kept.append(e)
            es = sorted(kept, key=lambda e: (e["seed"] is None, e["seed"]))
            means = np.array([np.mean(e["returns"]) for e in es])
            scores = np.array([norm(m) for m in means])
            entries.append({
                "recipe": es[0]["recipe"]["label"], "algo": es[0]["algo"],
                "backend": es[0]["backend"], "budget": steps, "seeds": [e["seed"] for e in es],
                "runs": [e["run"] for e in es], "n_seeds": len(es),
                "enough_seeds": len(es) >= protocol.min_seeds,
                "normalized": scores.tolist(), "iqm": iqm(scores),
                "iqm_ci95": bootstrap_interval(scores, iqm, protocol.bootstrap, protocol.ci,
                                               protocol.bootstrap_seed),
                "mean_return": float(means.mean()), "over_paper": float(means.mean()) / paper,
                "terminated": int(sum(e["terminated"] for e in es))})
        table["tasks"][task] = {"title": TASKS.get(task, {}).get("title", task),
                                "references": refs, "entries": entries}
    write_atomic(os.path.join(out, "leaderboard.json"), _json(table))
    write_atomic(os.path.join(out, "leaderboard.md"), markdown(table))
    return table


def _ci(ci) -> str:
    lo, hi = ci
    return "-" if not np.isfinite(lo) else f"[{lo:.2f}, {hi:.2f}]"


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


__all__ = ["BOOTSTRAP_RESAMPLES", "BUDGETS", "EVAL_EPISODES", "EVAL_SEED0", "MIN_SEEDS",
           "PROTOCOL_VERSION", "REFERENCES", "TASKS", "VARIANT_DRIVES", "BatchPolicy",
           "Protocol", "bootstrap_interval", "build", "cmaes_drive", "evaluate_run",
           "fingerprint", "iqm", "markdown", "play", "read_run", "recipe_of", "reference_policy",
           "reference_returns", "run_policy", "task_of", "variant_references"]
