"""Calibration of the peristaltic drive amplitude P: the force that gives the particles the
target transverse amplitude A, found by running the pump, and stored per configuration in a
JSON cache (``MICROPUMP_CACHE``, default ``~/.cache/micropump-env``) so that it is computed once.

The search (``calibrate_P``) runs pumps made by a caller-given ``make_pump(cfg)``, so this module
does not depend on the pump class (the pump asks for its P when built).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable

import numpy as np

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
    late = {"hold_rotation": False}
    key = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()
           if k not in ("P", "case", "preset") and late.get(k, object()) != v}
    return json.dumps({**key, "version": CALIBRATION_VERSION}, sort_keys=True)


def _load_cache() -> dict:
    path = cache_file()
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def _store(key: str, value: dict) -> None:
    path = cache_file()
    data = _load_cache()
    data[key] = value
    write_json_atomic(path, data)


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
        raise RuntimeError(f"calibrate_P: case {cfg.case}: no drive amplitude ran stably")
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
    """P for this configuration from the calibration cache, calibrating (and storing) it on
    first use."""
    key = calibration_key(cfg)
    known = _load_cache()
    if key in known:
        return float(known[key]["P"])
    res = calibrate_P(cfg, make_pump)
    _store(key, res)
    return float(res["P"])
