"""A result against a baseline's, meaningful whatever the baseline's sign.

A ratio ``R / R_base`` reads as "times the baseline" only when the baseline is positive: with
a negative baseline return an improvement gives a ratio below 1 (R = -0.1 over R_base = -1.0
is 0.1) and a worse result one above 1, and a zero baseline gives no number at all. So every
report that compares with a baseline gives two numbers:

- ``over_baseline(R, R_base)``: the ratio R / R_base where R_base > 0, else None (JSON
  ``null``): "x times the baseline";
- ``improvement(R, R_base)``: (R - R_base) / |R_base| where R_base != 0, else None: the gain
  in units of the baseline's magnitude, > 0 exactly when R is better than R_base (higher),
  whatever the sign of R_base; equal to ratio - 1 where the baseline is positive.

Both are None where a value is not finite (JSON has no NaN).
"""

from __future__ import annotations

import math

__all__ = ["improvement", "over_baseline"]


def _finite(x) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def over_baseline(value: float, base: float) -> float | None:
    """``value / base`` where ``base`` > 0 (a ratio that reads as "times the baseline"), else
    None; None where either is not finite."""
    if not (_finite(value) and _finite(base)) or float(base) <= 0:
        return None
    return float(value) / float(base)


def improvement(value: float, base: float) -> float | None:
    """``(value - base) / |base|``: > 0 when ``value`` is better (higher) than ``base``,
    whatever the sign of ``base``; None where ``base`` is 0 or either is not finite."""
    if not (_finite(value) and _finite(base)) or float(base) == 0:
        return None
    return (float(value) - float(base)) / abs(float(base))
