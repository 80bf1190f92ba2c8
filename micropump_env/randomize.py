"""Domain randomization of ``PeristalticPump-v1`` (``randomize=`` of the env and of its vector
env): at every reset each episode draws its own conditions from the env's seeded generator, so
that a policy can be judged on conditions it has not seen.

``randomize`` maps a key to its range:

- ``positions``: w >= 0 (um): per particle an x2 offset of the start, uniform in [-w, w]
  (kept ``WALL_CLEARANCE`` radii off the walls);
- ``trap_k``: (lo, hi) factors: the trap stiffness times a log-uniform factor;
- ``force_bound``: (lo, hi) factors: the drive amplitude bound (the force of action 1) times
  a log-uniform factor;
- ``nu``: (lo, hi) factors: the kinematic viscosity times a factor, one of ``LEVELS``
  log-spaced values;
- ``omega``: (lo, hi) factors: the drive frequency times a factor, one of ``LEVELS``
  log-spaced values.

Factors lie in [``MIN_FACTOR``, ``MAX_FACTOR``]. ``nu`` and ``omega`` change the fluid operator
(and omega the time step, which keeps its steps per period): they take discrete levels so that
each factorization is made once and cached; the env rebuilds its pump for them at reset
(without re-calibrating: the drive amplitude, trap stiffness and contact force keep their
nominal values in um^4/s^2 and um^3/s^2, as a physical set-up in another fluid or at another
frequency would). The native batched vector env steps pumps of one fluid configuration and
takes ``positions``, ``trap_k`` and ``force_bound``; for ``nu`` or ``omega`` use
``gym.make_vec(..., vectorization_mode="sync"|"async")``.

Draw order (the same in the single and the vector env, so sub-environment i equals the single
env seeded s + i): the factors in the order of ``KEYS``, then the position offsets, then the
start jitter.
"""

from __future__ import annotations

import numpy as np

from .arguments import Range

KEYS = ("nu", "omega", "trap_k", "force_bound", "positions")
FACTOR_KEYS = ("nu", "omega", "trap_k", "force_bound")
OPERATOR_KEYS = ("nu", "omega")  # change the fluid operator: single envs only
MIN_FACTOR, MAX_FACTOR = 0.25, 4.0
LEVELS = 9  # discrete log-spaced values of nu and omega factors in their range
# what check_randomize takes, in words (the env's `randomize` argument on the task pages)
RANGE = Range(
    text="a dict of ranges: `positions`: w >= 0 (um, x2 start offsets uniform in [-w, w]); "
    + ", ".join(f"`{k}`" for k in FACTOR_KEYS)
    + f": (lo, hi) factors of the nominal value with {MIN_FACTOR:g} <= lo <= hi <= "
    f"{MAX_FACTOR:g}; " + " and ".join(f"`{k}`" for k in OPERATOR_KEYS)
    + " not with the native vector env; with `warm_start=True` only `force_bound`",
    none="nominal conditions")


def check_randomize(randomize, batched: bool = False) -> dict:
    """``randomize`` checked and normalized ({key: (lo, hi)} or {"positions": w}); ValueError
    naming the key and its allowed range. ``batched``: the native vector env (no ``nu`` or
    ``omega``)."""
    if randomize is None:
        return {}
    if not isinstance(randomize, dict):
        raise ValueError(f"randomize={randomize!r}: must be a dict of ranges (keys "
                         f"{', '.join(KEYS)}) or None")
    out = {}
    for key, rng in randomize.items():
        if key not in KEYS:
            raise ValueError(f"randomize[{key!r}]: unknown; the keys are {', '.join(KEYS)}")
        if key == "positions":
            if isinstance(rng, bool) or not isinstance(rng, int | float) or not (
                    np.isfinite(rng) and rng >= 0):
                raise ValueError(f"randomize['positions']={rng!r}: must be a half-width >= 0 "
                                 "(um)")
            out[key] = float(rng)
            continue
        try:
            lo, hi = (float(v) for v in rng)
        except (TypeError, ValueError):
            raise ValueError(f"randomize[{key!r}]={rng!r}: must be a pair (lo, hi) of factors "
                             "of the nominal value") from None
        if not (MIN_FACTOR <= lo <= hi <= MAX_FACTOR):
            raise ValueError(f"randomize[{key!r}]=({lo:g}, {hi:g}): need {MIN_FACTOR:g} <= lo "
                             f"<= hi <= {MAX_FACTOR:g} (factors of the nominal value)")
        if batched and key in OPERATOR_KEYS:
            raise ValueError(f"randomize[{key!r}]: the native batched vector env steps pumps "
                             "of one fluid configuration; randomize nu or omega with "
                             "gym.make_vec(..., vectorization_mode='sync' or 'async')")
        out[key] = (lo, hi)
    return {k: out[k] for k in KEYS if k in out}


def draw(rng: np.random.Generator, spec: dict, n_particles: int) -> dict:
    """One episode's conditions: {key: factor} for the factor keys of ``spec`` and
    {"positions": (n,) x2 offsets (um)}, drawn from ``rng`` in the module's order."""
    out: dict = {}
    for key in FACTOR_KEYS:
        if key not in spec:
            continue
        lo, hi = spec[key]
        u = rng.uniform(0.0, 1.0)
        if key in OPERATOR_KEYS:  # one of LEVELS values (cached factorizations)
            u = np.round(u * (LEVELS - 1)) / (LEVELS - 1)
        out[key] = float(lo * (hi / lo) ** u)
    if "positions" in spec:
        w = spec["positions"]
        out["positions"] = rng.uniform(-w, w, size=n_particles)
    return out


__all__ = ["FACTOR_KEYS", "KEYS", "LEVELS", "MAX_FACTOR", "MIN_FACTOR", "OPERATOR_KEYS", "RANGE",
           "check_randomize", "draw"]
