"""The jump of an episode's return where the fluid's sub-step count changes, and the exact
gradient on either side of it.

The fluid stepper (``solvers.sem.navier_stokes``) cuts a step whose CFL number would pass
``cfl_max`` into dyadic sub-steps dt / 2^k; the number of sub-steps is a discrete function of
the state, so the return of an episode is piecewise smooth in the actions: smooth between the
points where the sub-step count of some fluid step changes, with a jump at each.

Along the line of actions a_k,i(s) = s sin(omega t_k - (i - 1) pi / 2) (control interval k at
its midpoint t_k, particle i = 1..6; s the amplitude in units of the force bound) of a case-II
pump (reduced preset) at ``--steps-per-period`` fluid steps a period (96, half the preset's
192: there the wave reaches the CFL limit for s between about 0.6 and 0.8), ``--intervals``
control intervals from ``reset(seed=0)``:

- a scan of ``--scan`` amplitudes over [``--s-lo``, ``--s-hi``] on the numpy env: the
  sub-step count of every control interval (``substeps``: fluid steps taken, the nominal
  ``n_sub`` where none is cut), and where the pattern changes;
- every switch between two scan points whose patterns differ, bisected on the numpy env to a
  bracket [s-, s+] of relative width ``--tol`` (one pattern at s-, the next at s+; then again
  from s+ until the right point's pattern is reached): the return R on each side and the
  relative jump |R(s+) - R(s-)| / |R(s-)|; their sum against R's change over the scan;
- at the first switch, the torch backend (float64, whole graph, one CPU thread): R and the
  autograd dR/ds at s- and s+ (the sub-step counts checked equal to numpy's; the smooth
  change |dR/ds| (s+ - s-) and the secant (R(s+) - R(s-)) / (s+ - s-) across the bracket),
  and at a point ``--away`` (relative) beyond each side the autograd dR/ds against a central
  difference of the numpy env (h = ``--h`` relative; the three points checked to take the same
  sub-steps).

The return is the sum of the rewards (the flux term: Q/(a^3 omega) times interval / T).
Prints JSON (``--out``: also written there); about 50 s on 2 busy cores:

    python benchmarks/substep_jump.py [--steps-per-period 96] [--intervals 8] [--out FILE]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401

N_PARTICLES = 6


def wave(env, n_intervals: int, shape: str = "sine") -> np.ndarray:
    """(n_intervals, 6) the unit-amplitude travelling wave at each interval's midpoint:
    ``"sine"``, or ``"square"`` (its sign: each particle at +-1)."""
    tau = env.omega * (np.arange(n_intervals) + 0.5) * env.control_interval
    w = np.sin(tau[:, None] - np.arange(N_PARTICLES)[None, :] * np.pi / 2)
    return np.sign(w) if shape == "square" else w


class Line:
    """The return of ``n`` control intervals of the actions s * ``wave`` from ``reset(seed)``,
    on a numpy env and a torch env of the same configuration."""

    def __init__(self, kwargs: dict, n: int, seed: int = 0, shape: str = "sine") -> None:
        self.envs = {bk: gym.make("PeristalticPump-v1", backend=bk, **kwargs).unwrapped
                     for bk in ("numpy", "torch")}
        self.n, self.seed = int(n), int(seed)
        self.base = wave(self.envs["numpy"], self.n, shape)
        self.n_sub = int(self.envs["numpy"].n_sub)
        self.calls = {"numpy": 0, "torch": 0}

    def numpy(self, s: float) -> tuple[float, tuple]:
        """(R, per interval the fluid steps taken) at amplitude ``s`` (float64 actions)."""
        env = self.envs["numpy"]
        env.reset(seed=self.seed)
        R, subs = 0.0, []
        for k in range(self.n):
            out = env.control.step(s * self.base[k][None])
            if out["terminated"].any():
                raise RuntimeError(f"s={s!r}: interval {k} terminated: {out['failures'][0]}")
            R += float(out["reward"][0])
            subs.append(int(out["substeps"][0]))
        self.calls["numpy"] += 1
        return R, tuple(subs)

    def torch(self, s: float) -> tuple[float, float, tuple]:
        """(R, dR/ds by reverse mode, the fluid steps taken per interval) on the torch env."""
        import torch

        env = self.envs["torch"]
        env.reset(seed=self.seed)
        p = torch.tensor(float(s), dtype=torch.float64, requires_grad=True)
        base = torch.tensor(self.base)
        R, subs = p.new_zeros(()), []
        for k in range(self.n):
            out = env.control.step((p * base[k])[None])
            if out["terminated"].any():
                raise RuntimeError(f"s={s!r}: interval {k} terminated: {out['failures'][0]}")
            R = R + out["reward"].sum()
            subs.append(int(out["substeps"][0]))
        (g,) = torch.autograd.grad(R, [p])
        self.calls["torch"] += 1
        return float(R.detach()), float(g), tuple(subs)


def bisect(line: Line, lo: tuple, hi: tuple, tol: float) -> dict:
    """Bisect the bracket between ``lo`` and ``hi`` ((s, R, sub-steps) with different
    sub-steps) to relative width ``tol``: one switch of the sub-steps of ``lo``."""
    (lo, R_lo, sub_lo), (hi, R_hi, sub_hi) = lo, hi
    if sub_lo == sub_hi:
        raise ValueError(f"[{lo}, {hi}]: the same sub-steps at both ends")
    while (hi - lo) > tol * abs(lo):
        mid = 0.5 * (lo + hi)
        R_mid, sub_mid = line.numpy(mid)
        if sub_mid == sub_lo:
            lo, R_lo = mid, R_mid
        else:
            hi, R_hi, sub_hi = mid, R_mid, sub_mid
    changed = [k for k in range(line.n) if sub_lo[k] != sub_hi[k]]
    return {"s_minus": lo, "s_plus": hi, "bracket_width": hi - lo, "R_minus": R_lo,
            "R_plus": R_hi, "jump": R_hi - R_lo, "relative_jump": abs(R_hi - R_lo) / abs(R_lo),
            "substeps_minus": list(sub_lo), "substeps_plus": list(sub_hi),
            "intervals_changed": changed}


def switches_in(line: Line, lo: tuple, hi: tuple, tol: float, most: int = 64) -> list[dict]:
    """Every switch between ``lo`` and ``hi`` ((s, R, sub-steps)) that bisection meets: the
    first one, then again from its right side until the sub-steps of ``hi`` are reached
    (``most`` at most)."""
    found = []
    while lo[2] != hi[2] and len(found) < most:
        sw = bisect(line, lo, hi, tol)
        found.append(sw)
        lo = (sw["s_plus"], sw["R_plus"], tuple(sw["substeps_plus"]))
    return found


def side(line: Line, s: float, h: float) -> dict:
    """At ``s``: autograd dR/ds on torch against the central difference (step h s) on numpy;
    the sub-steps at s - h s, s and s + h s must agree (else the difference spans a switch)."""
    R_t, g, sub_t = line.torch(s)
    (Rm, sm), (R0, s0), (Rp, sp) = (line.numpy(s * (1 - h)), line.numpy(s),
                                    line.numpy(s * (1 + h)))
    fd = (Rp - Rm) / (2 * h * s)
    return {"s": s, "R_torch": R_t, "R_numpy": R0, "R_torch_minus_numpy": R_t - R0,
            "dR_ds_autograd": g, "dR_ds_central_difference": fd,
            "relative_difference": abs(g - fd) / abs(fd),
            "substeps_same_in_difference": sm == s0 == sp, "substeps_torch_equal_numpy":
            sub_t == s0, "substeps": list(s0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="II", choices=["I", "II", "III"],
                    help="the pump's case (the projection scheme; IV and V never sub-step)")
    ap.add_argument("--steps-per-period", type=int, default=96,
                    help="fluid steps a drive period (0: the preset's, 192 in II and III)")
    ap.add_argument("--shape", default="sine", choices=["sine", "square"],
                    help="the travelling wave's shape (square: its sign)")
    ap.add_argument("--intervals", type=int, default=8, help="control intervals (T/16 each)")
    ap.add_argument("--s-lo", type=float, default=0.6, help="scan start (force bounds)")
    ap.add_argument("--s-hi", type=float, default=0.8, help="scan end (force bounds)")
    ap.add_argument("--scan", type=int, default=21, help="amplitudes in the scan")
    ap.add_argument("--tol", type=float, default=1e-7, help="relative width of a bracket")
    ap.add_argument("--away", type=float, default=1e-3,
                    help="relative distance of the gradient check from the bracket")
    ap.add_argument("--h", type=float, default=1e-5, help="central difference step (relative)")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    kwargs = {"case": args.case}
    if args.steps_per_period:
        kwargs["steps_per_period"] = args.steps_per_period
    line = Line(kwargs, args.intervals, shape=args.shape)
    grid = np.linspace(args.s_lo, args.s_hi, args.scan)
    scan = [line.numpy(float(s)) for s in grid]
    changes = [i for i in range(len(grid) - 1) if scan[i][1] != scan[i + 1][1]]
    if not changes:
        raise SystemExit(f"no change of the sub-steps in [{args.s_lo}, {args.s_hi}]")
    switches = [sw for i in changes for sw in switches_in(
        line, (float(grid[i]), *scan[i]), (float(grid[i + 1]), *scan[i + 1]), args.tol)]
    first = switches[0]
    at = {"minus": line.torch(first["s_minus"]), "plus": line.torch(first["s_plus"])}
    for key, (R_t, g, sub_t) in at.items():
        first[f"R_torch_{key}"] = R_t
        first[f"dR_ds_autograd_{key}"] = g
        first[f"substeps_torch_equal_numpy_{key}"] = list(sub_t) == first[f"substeps_{key}"]
    first["smooth_change_across_bracket"] = abs(first["dR_ds_autograd_minus"]) * (
        first["s_plus"] - first["s_minus"])
    first["secant_across_bracket"] = first["jump"] / (first["s_plus"] - first["s_minus"])
    checks = {"below": side(line, first["s_minus"] * (1 - args.away), args.h),
              "above": side(line, first["s_plus"] * (1 + args.away), args.h)}
    rel = [sw["relative_jump"] for sw in switches]
    jumps = [sw["jump"] for sw in switches]
    emit({"machine": {**machine(), "torch": torch.__version__, "torch_threads": 1},
          "env": "PeristalticPump-v1", "env_kwargs": kwargs, "intervals": args.intervals,
          "n_sub": line.n_sub, "reset_seed": line.seed,
          "actions": ("s * sin(omega t_k - (i-1) pi/2)" if args.shape == "sine" else
                      "s * sign(sin(omega t_k - (i-1) pi/2))") + ", t_k the interval's midpoint",
          "scan": {"s": grid.tolist(), "R": [r for r, _ in scan],
                   "substeps": [list(sub) for _, sub in scan]},
          "switches": switches,
          "relative_jump": {"min": min(rel), "median": float(np.median(rel)), "max": max(rel),
                            "count": len(rel)},
          "jumps_total": {"signed": float(np.sum(jumps)),
                          "absolute": float(np.sum(np.abs(jumps))),
                          "R_change_over_scan": scan[-1][0] - scan[0][0]},
          "gradient_checks": checks, "evaluations": line.calls,
          "wall_s": time.perf_counter() - t0}, args.out)


if __name__ == "__main__":
    main()
