"""Calibration of the peristaltic drive amplitude P: the force that gives the particles the
target transverse amplitude A, found by running the pump, and stored per configuration in a
JSON cache (``MICROPUMP_CACHE``, default ``~/.cache/micropump-env``) so that it is computed once.

The search (``calibrate_P``) runs pumps made by a caller-given ``make_pump(cfg)``, so this module
does not depend on the pump class (the pump asks for its P when built).

The cache survives crashes and concurrent runs:

- a damaged cache file (not JSON, truncated, not a JSON object) is moved aside to
  ``calibration.json.damaged-<timestamp>`` in the same folder, named in a
  ``CalibrationCacheWarning``, and rebuilt; a damaged entry (not an object with a finite
  ``P`` > 0) is recalibrated and overwritten, the other entries kept;
- a cache that cannot be written (``MICROPUMP_CACHE`` below a regular file, a read-only folder)
  is warned about once per process and path; the calibration is kept in memory, so later pumps
  of the same configuration in this process reuse it;
- the read-modify-write of the file holds ``filelock.FileLock`` on ``calibration.json.lock``
  beside it and re-reads the file inside the lock, so concurrent writers lose no entry;
  calibrating runs outside the lock, and an entry that another process stored meanwhile wins.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from collections.abc import Callable

import numpy as np
from filelock import FileLock

from solvers.io import write_json_atomic
from solvers.sem import CFLError

# 2: after a CFL failure, bisect instead of halving P; 3: inertial cases measure the amplitude
# in the sixth period, not the second
CALIBRATION_VERSION = 3
# P starts from the Stokes drag of the target motion, 6 pi mu a A omega, times this factor for
# the extra drag of the channel walls
WALL_DRAG_FACTOR = 3.0
CALIBRATION_PERIODS = 2.0  # periods run per trial drive; the amplitude is that of the last
INERTIAL_CALIBRATION_PERIODS = 6.0  # the same for inertial flow (omega a^2 / nu > 10)
CALIBRATION_ITERATIONS = 4  # trial drives that ran (plus up to 3 that failed)
CALIBRATION_RTOL = 0.02  # stop when the amplitude is within this fraction of A


def cache_file() -> str:
    """The calibration cache: ``$MICROPUMP_CACHE/calibration.json``."""
    base = os.environ.get("MICROPUMP_CACHE", os.path.join(os.path.expanduser("~"), ".cache",
                                                          "micropump-env"))
    return os.path.join(base, "calibration.json")


def calibration_key(cfg) -> str:
    """The cache key of a resolved configuration: every field but P, case and preset (which
    only select the other fields), and the calibration version."""
    # options added later enter the key only when set, so older entries stay valid
    late = {"hold_rotation": False, "kT": 0.0, "peclet": None}
    key = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()
           if k not in ("P", "case", "preset") and late.get(k, object()) != v}
    return json.dumps({**key, "version": CALIBRATION_VERSION}, sort_keys=True)


LOCK_TIMEOUT_S = 60.0  # seconds to wait for the cache lock before keeping a result in memory


class CalibrationError(ValueError):
    """No drive amplitude P gives the target amplitude: every one tried failed."""


class CalibrationCacheWarning(UserWarning):
    """The calibration cache was damaged (moved aside and rebuilt, or an entry recalibrated), or
    cannot be read or written (calibrations are kept in memory for this process)."""


class _DamagedCacheError(ValueError):
    """The cache file holds no JSON object of entries (the message says why)."""


# calibrations that could not be written, by (cache file, key): reused in this process
_unsaved: dict[tuple[str, str], dict] = {}
# cache files already warned about as unwritable in this process
_warned_unwritable: set[str] = set()


def _entry_problem(value) -> str | None:
    """Why a cache entry is unusable; None when it is an object with a finite ``P`` > 0."""
    if not isinstance(value, dict):
        return f"not an object but {type(value).__name__} {value!r:.60}"
    if "P" not in value:
        return 'no "P"'
    P = value["P"]
    try:
        ok = not isinstance(P, bool) and isinstance(P, int | float) and math.isfinite(P) and P > 0
    except OverflowError:  # an integer too large for a float
        ok = False
    return None if ok else f'"P"={P!r:.60} is not a finite number > 0'


def _read_cache(path: str) -> dict:
    """The entries of the cache file (``{}`` when there is none). Raises ``_DamagedCacheError`` when
    the file holds no JSON object, ``OSError`` when it cannot be read."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        return {}
    try:
        data = json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError, nesting
        raise _DamagedCacheError(f"not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise _DamagedCacheError(f"a JSON {type(data).__name__}, not an object of entries")
    return data


def _move_aside(path: str) -> str:
    """Rename the damaged cache file to ``<path>.damaged-<timestamp>``; return the new name."""
    stamp = time.strftime("%Y%m%dT%H%M%S")
    aside, n = f"{path}.damaged-{stamp}", 1
    while os.path.exists(aside):
        n += 1
        aside = f"{path}.damaged-{stamp}-{n}"
    os.replace(path, aside)
    return aside


def _cached(path: str, key: str) -> dict | None:
    """The usable entry for ``key`` (from this process's unsaved calibrations, else the cache
    file), or None. Read without the lock: the file is replaced atomically. A damaged or
    unreadable file counts as no entry here; storing repairs it (or warns)."""
    if (path, key) in _unsaved:
        return _unsaved[(path, key)]
    try:
        data = _read_cache(path)
    except (OSError, _DamagedCacheError):
        return None
    if key not in data:
        return None
    problem = _entry_problem(data[key])
    if problem is not None:
        warnings.warn(f"calibration cache {path}: damaged entry ({problem}) for key {key}; "
                      "recalibrating and overwriting it", CalibrationCacheWarning, stacklevel=3)
        return None
    return data[key]


def store_calibration(key: str, value: dict, path: str | None = None) -> dict:
    """Add the calibration ``value`` (a dict with a finite ``"P"`` > 0) under ``key`` to the cache
    file ``path`` (default ``cache_file()``), and return the entry the cache now holds.

    The read-modify-write holds ``FileLock(path + ".lock")`` and re-reads the file inside it,
    so concurrent writers lose no entry. A usable entry that is already there (another process
    calibrated the same configuration meanwhile) is kept and returned; a damaged one is
    overwritten. A damaged file is moved aside (``<path>.damaged-<timestamp>``) and rebuilt,
    with a ``CalibrationCacheWarning``. When the cache cannot be used (an ``OSError``: no
    folder can be made there, a read-only folder, the lock not acquired in ``LOCK_TIMEOUT_S``)
    the value is kept in memory for this process, with one warning per process and path."""
    if not isinstance(key, str):
        raise TypeError(f"store_calibration: key must be a str, not {type(key).__name__}")
    problem = _entry_problem(value)
    if problem is not None:
        raise ValueError(f"store_calibration: calibration for key {key} unusable: {problem}")
    path = cache_file() if path is None else os.fspath(path)
    try:
        with FileLock(path + ".lock", timeout=LOCK_TIMEOUT_S):
            try:
                data = _read_cache(path)
            except _DamagedCacheError as e:
                aside = _move_aside(path)
                warnings.warn(f"calibration cache {path} is damaged ({e}): moved aside to "
                              f"{aside} and rebuilt", CalibrationCacheWarning, stacklevel=2)
                data = {}
            if key in data and _entry_problem(data[key]) is None:
                return data[key]
            data[key] = value
            write_json_atomic(path, data)
    except OSError as e:
        _unsaved[(path, key)] = value
        if path not in _warned_unwritable:
            _warned_unwritable.add(path)
            warnings.warn(f"calibration cache {path} cannot be read or written "
                          f"({type(e).__name__}: {e}); keeping calibrations in memory for this "
                          "process only", CalibrationCacheWarning, stacklevel=2)
    return value


def calibrate_P(cfg, make_pump: Callable, periods: float | None = None,
                iterations: int = CALIBRATION_ITERATIONS, rtol: float = CALIBRATION_RTOL
                ) -> dict:
    """Find the drive amplitude P that gives the transverse amplitude A (secant on the measured
    amplitude of the last of ``periods`` periods; P starts from the Stokes estimate
    6 pi mu a A omega times ``WALL_DRAG_FACTOR``). A drive that fails (exceeds the CFL limit:
    the particles slam into the walls) bounds the search: the next try is midway between the
    strongest drive that ran and the weakest that failed. ``periods`` defaults to
    ``CALIBRATION_PERIODS``, and to ``INERTIAL_CALIBRATION_PERIODS`` for inertial flow, whose
    response to a drive changes for several periods while the mean flow builds up
    (docs/pumps.md, case I). ``make_pump(cfg)`` builds a pump of configuration ``cfg``.

    Returns ``{"P", "amplitude", "history"}`` (history: the (P, amplitude) pairs that ran)."""
    cfg = cfg.resolved()
    if periods is None:
        periods = INERTIAL_CALIBRATION_PERIODS if cfg.inertial else CALIBRATION_PERIODS
    P = 6 * np.pi * cfg.nu * cfg.a * cfg.A * cfg.omega * WALL_DRAG_FACTOR
    hist: list = []
    P_fail = np.inf
    for _ in range(iterations + 3):
        pump = make_pump(dataclasses.replace(cfg, P=P))
        try:
            pump.run_recording(periods)
        except CFLError:
            P_fail = min(P_fail, P)
            ran = [h[0] for h in hist if h[0] < P_fail]
            P = 0.5 * (max(ran) + P_fail) if ran else 0.5 * P
            continue
        amp = pump.amplitude(1)
        hist.append((P, amp))
        if len(hist) >= iterations or abs(amp / cfg.A - 1) < rtol:
            break
        P = _next_trial(hist, cfg.A, amp)
        if P >= P_fail:
            P = 0.5 * (hist[-1][0] + P_fail)
    if not hist:
        raise CalibrationError(
            f"A={cfg.A:g}: case {cfg.case}: no drive amplitude P ran stably toward this target "
            f"amplitude ({iterations + 3} tries, the weakest P={P_fail:.4g} failed by the CFL "
            "limit); choose a smaller A or more steps_per_period, or give P")
    P_best, amp_best = min(hist, key=lambda h: abs(h[1] - cfg.A))
    return {"P": float(P_best), "amplitude": float(amp_best), "history": hist}


def _next_trial(hist: list, A: float, amp: float) -> float:
    """Secant step on amplitude(P) toward A (proportional scaling after the first try)."""
    if len(hist) >= 2 and hist[-1][1] != hist[-2][1]:
        (P0, a0), (P1, a1) = hist[-2], hist[-1]
        P = P1 + (A - a1) * (P1 - P0) / (a1 - a0)
    else:
        P = hist[-1][0] * A / max(amp, 1e-6)
    return float(max(P, 1e-9))


def load_or_calibrate_P(cfg, make_pump: Callable) -> float:
    """P for this configuration from the calibration cache, calibrating (and storing, see
    ``store_calibration``) it on first use. Calibrating runs outside the cache lock; an entry
    another process stored meanwhile wins."""
    key = calibration_key(cfg)
    path = cache_file()
    known = _cached(path, key)
    if known is not None:
        return float(known["P"])
    res = calibrate_P(cfg, make_pump)
    return float(store_calibration(key, res, path)["P"])


__all__ = ["CalibrationCacheWarning", "CalibrationError", "cache_file", "calibrate_P",
           "calibration_key", "load_or_calibrate_P", "store_calibration"]
