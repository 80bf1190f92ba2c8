"""The statistics of the leaderboard (docs/leaderboard.md), as rliable defines them (Agarwal et
al., "Deep reinforcement learning at the edge of the statistical precipice", NeurIPS 2021;
``rliable.metrics`` and ``rliable.library``), computed here: rliable's bootstrap needs the
``arch`` package, which does not import beside this project's pandas.

Scores come as one array per task (``by_task``: the normalized scores of an agent's runs on
each task; the tasks may hold different numbers of runs, where rliable's matrix holds the same
number on every task):

- ``iqm``: the interquartile mean, the mean of the middle 50 % (``scipy.stats.trim_mean`` at
  0.25, as ``rliable.metrics.aggregate_iqm``); over tasks, of every run of every task pooled;
- ``stratified_bootstrap``: the percentile interval of a statistic over resamples that draw,
  within each task, as many runs as it has, with replacement (``rliable.library``'s
  ``StratifiedBootstrap`` over runs, ``task_bootstrap=False``): each resample keeps the
  per-task counts;
- ``probability_of_improvement``: P(X > Y), per task the probability that a run of X scores
  above a run of Y, ties counting one half (the Mann-Whitney U statistic over nx * ny, as
  ``rliable.metrics.probability_of_improvement``), averaged over the tasks;
  ``improvement_interval`` its interval, X's and Y's runs resampled independently within each
  task (``StratifiedIndependentBootstrap``);
- ``performance_profile``: the fraction of runs (pooled over tasks) whose score is above each
  threshold tau (``rliable.library.create_performance_profile``, score distributions), with
  ``profile_band`` its bootstrap band;
- ``curve_iqm``: the IQM over seeds at each point of a learning curve, with its band.

Every interval is a percentile interval of ``resamples`` resamples drawn from
``numpy.random.default_rng(seed)``: the same inputs give the same interval.
"""

from __future__ import annotations

import numpy as np

BOOTSTRAP_RESAMPLES = 2000  # rliable's default for profiles; the leaderboard's for all
CI = 0.95
TRIM = 0.25  # the IQM: cut a quarter at each end

__all__ = ["BOOTSTRAP_RESAMPLES", "CI", "TRIM", "bootstrap_interval", "curve_iqm",
           "improvement_interval", "iqm", "performance_profile", "pooled_iqm",
           "probability_of_improvement", "profile_band", "stratified_bootstrap",
           "stratified_resamples"]


def iqm(x, axis=None) -> float | np.ndarray:
    """Interquartile mean: the mean of the middle 50 % of ``x`` (scipy's ``trim_mean`` at
    ``TRIM``, as rliable; over ``axis``, default all of ``x``)."""
    from scipy.stats import trim_mean

    out = trim_mean(np.asarray(x, dtype=float), TRIM, axis=axis)
    return float(out) if np.ndim(out) == 0 else out


def _check_ci(ci: float, resamples: int) -> None:
    if isinstance(ci, bool) or not isinstance(ci, int | float) or not 0 < ci < 1:
        raise ValueError(f"ci={ci!r}: must be a coverage in (0, 1), e.g. 0.95")
    if isinstance(resamples, bool) or not isinstance(resamples, int | np.integer) or \
            resamples < 1:
        raise ValueError(f"resamples={resamples!r}: must be an integer >= 1")


def _percentiles(stats: np.ndarray, ci: float) -> tuple:
    """The (lower, upper) percentile bounds of the bootstrap statistics ``stats`` (resamples
    on axis 0), as arch's ``conf_int(method="percentile")`` (linear interpolation)."""
    lo, hi = np.quantile(stats, [(1 - ci) / 2, 1 - (1 - ci) / 2], axis=0)
    return lo, hi


def bootstrap_interval(x, stat=iqm, resamples: int = BOOTSTRAP_RESAMPLES, ci: float = CI,
                       seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over the entries of ``x`` (one task:
    ``resamples`` resamples with replacement from a generator seeded ``seed``); (nan, nan)
    for fewer than two entries. With 2 or 3 entries it is the range of the entries (IQM of
    3 values is their mean; the resample of the smallest value three times has probability
    1/27, above the 2.5 % quantile): ``docs/leaderboard.md`` shows the range for such rows."""
    _check_ci(ci, resamples)
    x = np.asarray(x, dtype=float)
    if x.size < 2:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(int(resamples), x.size))
    stats = np.array([stat(x[i]) for i in idx])
    lo, hi = _percentiles(stats, ci)
    return float(lo), float(hi)


def _tasks(by_task, name: str = "by_task") -> list[np.ndarray]:
    tasks = [np.asarray(s, dtype=float).ravel() for s in by_task]
    if not tasks or any(t.size == 0 for t in tasks):
        raise ValueError(f"{name}: must hold the scores of at least one run on each of at "
                         "least one task")
    if any(not np.all(np.isfinite(t)) for t in tasks):
        raise ValueError(f"{name}: scores must be finite numbers")
    return tasks


def stratified_resamples(by_task, resamples: int = BOOTSTRAP_RESAMPLES,
                         rng: np.random.Generator | None = None) -> list[np.ndarray]:
    """Per task, ``resamples`` resamples of its runs: an array (resamples, n_task) of the
    task's scores drawn with replacement from its own runs (``rng``, default seeded 0). Each
    resample keeps every task's count of runs (rliable's ``StratifiedBootstrap``)."""
    tasks = _tasks(by_task)
    rng = np.random.default_rng(0) if rng is None else rng
    return [t[rng.integers(0, t.size, size=(int(resamples), t.size))] for t in tasks]


def pooled_iqm(by_task) -> float:
    """The IQM of every run of every task pooled (``rliable.metrics.aggregate_iqm`` of the
    runs x tasks matrix; a task with more runs weighs more)."""
    return iqm(np.concatenate(_tasks(by_task)))


def stratified_bootstrap(by_task, resamples: int = BOOTSTRAP_RESAMPLES, ci: float = CI,
                         seed: int = 0) -> tuple[float, float]:
    """The percentile interval of ``pooled_iqm`` over stratified resamples
    (``stratified_resamples``: runs resampled within each task, ``resamples`` of them from a
    generator seeded ``seed``)."""
    _check_ci(ci, resamples)
    drawn = stratified_resamples(by_task, resamples, np.random.default_rng(seed))
    stats = iqm(np.concatenate(drawn, axis=1), axis=1)
    lo, hi = _percentiles(stats, ci)
    return float(lo), float(hi)


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) on one task, over the last axis of ``x`` (..., nx) and ``y`` (..., ny): the
    fraction of pairs with x > y, a tie counting one half (U / (nx * ny))."""
    xs, ys = x[..., :, None], y[..., None, :]
    return np.mean((xs > ys) + 0.5 * (xs == ys), axis=(-2, -1))


def probability_of_improvement(x_by_task, y_by_task) -> float:
    """P(X > Y) averaged over the tasks (``rliable.metrics.probability_of_improvement``):
    per task the fraction of (run of X, run of Y) pairs in which X's run scores higher, a tie
    counting one half. ``x_by_task`` and ``y_by_task``: the scores of each, one array per
    task, in the same order of tasks."""
    xs, ys = _tasks(x_by_task, "x_by_task"), _tasks(y_by_task, "y_by_task")
    if len(xs) != len(ys):
        raise ValueError(f"x_by_task has {len(xs)} tasks, y_by_task {len(ys)}: must be the "
                         "same tasks")
    return float(np.mean([_improvement(x, y) for x, y in zip(xs, ys, strict=True)]))


def improvement_interval(x_by_task, y_by_task, resamples: int = BOOTSTRAP_RESAMPLES,
                         ci: float = CI, seed: int = 0) -> tuple[float, float]:
    """The percentile interval of ``probability_of_improvement`` over resamples that draw X's
    runs and Y's runs independently within each task (rliable's
    ``StratifiedIndependentBootstrap``), from a generator seeded ``seed``."""
    _check_ci(ci, resamples)
    xs, ys = _tasks(x_by_task, "x_by_task"), _tasks(y_by_task, "y_by_task")
    if len(xs) != len(ys):
        raise ValueError(f"x_by_task has {len(xs)} tasks, y_by_task {len(ys)}: must be the "
                         "same tasks")
    rng = np.random.default_rng(seed)
    rx = stratified_resamples(xs, resamples, rng)
    ry = stratified_resamples(ys, resamples, rng)
    stats = np.mean([_improvement(a, b) for a, b in zip(rx, ry, strict=True)], axis=0)
    lo, hi = _percentiles(stats, ci)
    return float(lo), float(hi)


def performance_profile(by_task, taus) -> np.ndarray:
    """The score distribution at each threshold of ``taus``: the fraction of runs, pooled over
    the tasks, whose score is above tau (strictly, as ``rliable.library``'s
    ``run_score_deviation``)."""
    pooled = np.concatenate(_tasks(by_task))
    taus = np.asarray(taus, dtype=float)
    return np.mean(pooled[:, None] > taus[None, :], axis=0)


def profile_band(by_task, taus, resamples: int = BOOTSTRAP_RESAMPLES, ci: float = CI,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The percentile band (lower, upper; one value per tau) of ``performance_profile`` over
    stratified resamples of the runs (``stratified_resamples``, seeded ``seed``)."""
    _check_ci(ci, resamples)
    drawn = np.concatenate(stratified_resamples(by_task, resamples,
                                                np.random.default_rng(seed)), axis=1)
    taus = np.asarray(taus, dtype=float)
    stats = np.mean(drawn[:, :, None] > taus[None, None, :], axis=1)  # (resamples, taus)
    return _percentiles(stats, ci)


def curve_iqm(curves, resamples: int = BOOTSTRAP_RESAMPLES, ci: float = CI,
              seed: int = 0) -> dict:
    """The IQM over seeds of learning curves and its band: ``curves`` a list of (steps,
    values) pairs, one a seed (steps increasing). The seeds are compared where they all have
    a record: each curve is interpolated linearly onto the union of their steps within the
    range every curve covers. Returns ``{"steps", "iqm", "lo", "hi"}`` (lists; the band a
    percentile interval over resamples of the seeds, each resample one draw of whole
    curves; nan with fewer than two seeds); empty lists where the curves share no range."""
    _check_ci(ci, resamples)
    pairs = [(np.asarray(s, dtype=float), np.asarray(v, dtype=float)) for s, v in curves]
    if not pairs or any(s.size == 0 or s.shape != v.shape for s, v in pairs):
        raise ValueError("curves: each must be (steps, values) of the same positive length")
    start, stop = max(s[0] for s, _ in pairs), min(s[-1] for s, _ in pairs)
    grid = np.unique(np.concatenate([s for s, _ in pairs]))
    grid = grid[(grid >= start) & (grid <= stop)]
    if grid.size == 0:
        return {"steps": [], "iqm": [], "lo": [], "hi": []}
    Y = np.stack([np.interp(grid, s, v) for s, v in pairs])  # (seeds, points)
    mid = iqm(Y, axis=0)
    if len(Y) < 2:
        lo = hi = np.full(grid.size, np.nan)
    else:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, len(Y), size=(int(resamples), len(Y)))
        lo, hi = _percentiles(iqm(Y[idx], axis=1), ci)
    return {"steps": grid.tolist(), "iqm": np.atleast_1d(mid).tolist(), "lo": lo.tolist(),
            "hi": hi.tolist()}
