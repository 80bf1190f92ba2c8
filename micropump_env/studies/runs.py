"""One pump run with the paper's drive, summarized: what ``micropump pump`` prints and what the
reproduction report and the examples build on."""

from __future__ import annotations

import time

import numpy as np

from ..pumps import GearPump, PeristalticConfig, PeristalticPump

__all__ = ["PUMPING_DIRECTION", "check_periods", "run_gear", "run_peristaltic"]

# The sign convention of the pumped flux: the paper's wave travels toward -x1 and so does the
# fluid it pumps (as the gear's counter-rotation pumps it); the pumped flux is
# PUMPING_DIRECTION x Q, positive when the drive pumps, as the envs' reward (direction=-1)
PUMPING_DIRECTION = -1


def check_periods(periods: int) -> int:
    """``periods`` as an int; ValueError unless it is an integer >= 2."""
    if (isinstance(periods, bool) or not np.isfinite(periods) or int(periods) != periods
            or periods < 2):
        raise ValueError(f"periods={periods!r}: need an integer >= 2 (the first is start-up)")
    return int(periods)


def run_peristaltic(cfg: PeristalticConfig, periods: int = 3, progress: bool = False,
                    seed: int | None = None, **backend) -> tuple[PeristalticPump, dict]:
    """Run the peristaltic pump for a period-mean flux (``cfg.averaging``: ``periods``, the
    first skipped; inertial case I: at least 12, averaged after the fourth) and summarize:
    the pumped flux (``PUMPING_DIRECTION`` x Q: positive is pumping) and Q along +x1, in units
    of a^3 omega, P, the measured and target amplitude (um), the periods run and averaged,
    and kT and the Peclet number (``seed``: of the thermal noise). ``backend``: the pump's
    ``backend``, ``device`` and ``dtype`` (``BatchPeristalticPump``; default numpy)."""
    periods = check_periods(periods)
    t0 = time.perf_counter()
    pump = PeristalticPump(cfg, **backend)
    if pump.kT:
        pump.rng = np.random.default_rng(seed)
        pump.reset()
    run, last = pump.cfg.averaging(periods)
    if progress:
        from tqdm import tqdm

        for _ in tqdm(range(run), desc=f"case {pump.cfg.case} (periods)", leave=False):
            pump.run_recording(1)
    else:
        pump.run_recording(run)
    c = pump.cfg
    Q = pump.Q_over_a3omega(last)
    out = {"case": c.case, "preset": c.preset, "hold": c.hold,
           "pumped_Q_over_a3omega": PUMPING_DIRECTION * Q, "Q_over_a3omega": Q, "P": pump.P,
           "amplitude": pump.amplitude(1), "target_amplitude": c.A, "averaged_periods": last,
           "periods_run": run, "omega": c.omega, "nu": c.nu, "W3": c.W3, "scheme": c.scheme,
           "kT": pump.kT, "peclet": pump.peclet if pump.kT else None,
           "seconds": time.perf_counter() - t0}
    return pump, out


def run_gear(preset: str = "reduced", periods: int = 3, seed: int | None = None, **config
             ) -> tuple[GearPump, dict]:
    """Run the gear pump with its baseline drive and summarize: the net pumped flux
    (``PUMPING_DIRECTION`` x Q) and Q along +x1 over all periods but the first, in a^3 omega,
    the peak |Q|, the largest deviation from the prescribed orbit (um) after the first period,
    and the mean flux of every period (``seed``: of the thermal noise, with ``kT`` or
    ``peclet`` in ``config``)."""
    periods = check_periods(periods)
    t0 = time.perf_counter()
    g = GearPump(preset=preset, **config)
    if g.kT:
        g.rng = np.random.default_rng(seed)
        g.reset()
    g.run_periods(periods)
    n0 = g.steps_per_period
    Q = np.asarray(g.Q_hist)
    dev = float(max(g.deviation[n0:]))
    Qm = g.Q_over_a3omega(periods - 1)
    out = {"preset": preset, "pumped_Q_over_a3omega": PUMPING_DIRECTION * Qm,
           "Q_over_a3omega": Qm,
           "orbit_deviation": dev, "orbit_deviation_over_a": dev / g.cfg.a,
           "averaged_periods": periods - 1,
           "Q_peak_over_a3omega": float(np.abs(Q[n0:]).max() / g.a3omega),
           "period_means": [float(Q[k * n0:(k + 1) * n0].mean() / g.a3omega)
                            for k in range(periods)],
           "kT": g.kT, "peclet": g.peclet if g.kT else None,
           "seconds": time.perf_counter() - t0}
    return g, out
