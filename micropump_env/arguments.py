"""The allowed range of every argument of the environments, declared once.

A ``Range`` says which values one argument takes; the code that checks the argument
(``Range.check``: ValueError naming the argument and its range) and the task pages
(``Range.describe``, docs/envs/) read the same object. The fields of the pump configurations
(``PeristalticConfig``, ``GearConfig``) carry theirs as dataclass field metadata
(``ranged(default, ...)``, read back by ``field_range``); the environment arguments that are
not configuration fields (control interval, direction, power cost, ...) are declared in the
table of their environment class (``PumpEnv.ARGUMENTS``).

What a range cannot check by itself (a condition on several arguments, such as a control
interval that must be a whole number of fluid steps) is stated in its ``text`` and checked by
the code that owns the condition.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Callable, Mapping

import numpy as np

RANGE_KEY = "range"  # the dataclass field metadata key of a Range


def _num(x: float) -> str:
    """A bound for a message or a page: 4 significant digits, whole numbers as integers."""
    x = float(x)
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return f"{x:.4g}"


def _choice(value) -> str:
    if isinstance(value, str):
        return json.dumps(value)
    return str(value)


@dataclasses.dataclass(frozen=True)
class Range:
    """The values one argument takes.

    ``what``: the argument in words, for messages ("the drive amplitude"); ``low``/``high``:
    numeric bounds (``high`` may be a function of the other values, ``high_text`` its
    formula, ``high_why`` why); ``low_strict``/``high_strict``: the bound itself is refused;
    ``real``: a finite number without bounds; ``integer``: whole numbers only (bounds
    ``low``, ``high``); ``multiple``: a multiple of this integer where the text says
    (checked by the code that owns the condition); ``choices``: the allowed values; ``none``:
    what None stands for (None is refused when it is not set); ``unit``; ``text``: a further
    condition in words."""

    what: str = ""
    low: float | None = None
    low_strict: bool = False
    high: float | Callable[[Mapping], float] | None = None
    high_strict: bool = False
    high_text: str = ""
    high_why: str = ""
    real: bool = False
    integer: bool = False
    multiple: int | None = None
    choices: tuple | None = None
    none: str | None = None
    unit: str = ""
    text: str = ""

    @property
    def numeric(self) -> bool:
        """Whether the values are numbers that ``check`` bounds."""
        return self.choices is None and (self.real or self.integer or self.low is not None
                                         or self.high is not None)

    def high_value(self, values: Mapping | None) -> float | None:
        """The upper bound where the other arguments are ``values`` (None: unbounded)."""
        if callable(self.high):
            return None if values is None else float(self.high(values))
        return self.high

    # -- the page text ------------------------------------------------------------------------
    def describe(self, defaults: Mapping) -> str:
        """The range in words (``defaults``: the configuration's defaults, for a bound that
        depends on them)."""
        parts: list[str] = []
        if self.choices is not None:
            vals = [_choice(c) for c in self.choices]
            parts.append(" or ".join(vals) if len(vals) <= 2 else "one of " + ", ".join(vals))
        elif self.numeric:
            parts.append(" ".join(["integer" if self.integer else "finite number",
                                   self._bounds(defaults)]).strip())
            if self.multiple is not None:
                parts.append(f"a multiple of {self.multiple}")
        out = ", ".join(parts)
        if self.unit:
            out += f" ({self.unit})"
        if self.what:
            out = f"{out}; {self.what}" if out else self.what
        if self.text:
            out = f"{out}; {self.text}" if out else self.text
        if self.none is not None:
            out = f"{out}; None: {self.none}" if out else f"None: {self.none}"
        return out

    def _bounds(self, values: Mapping | None) -> str:
        bounds = []
        if self.low is not None:
            bounds.append(f"{'>' if self.low_strict else '>='} {_num(self.low)}")
        high = self.high_value(values)
        if high is not None:
            at = f"{self.high_text} = {_num(high)} at the defaults" if self.high_text else ""
            bounds.append(f"{'<' if self.high_strict else '<='} {at or _num(high)}")
        return " and ".join(bounds)

    # -- the check ----------------------------------------------------------------------------
    def check(self, name: str, value, values: Mapping | None = None):
        """``value`` checked (a float for a real range, an int for an integer one, the value
        itself for choices) or ValueError naming ``name`` and the range. ``values``: the
        other arguments, for an upper bound that depends on them. A range that is only
        ``text`` checks nothing here (its owner checks it)."""
        if value is None:
            if self.none is not None:
                return None
            if self.choices is None and not self.numeric:
                raise ValueError(f"{name}=None: {self.what or 'the value'} must be given "
                                 f"({self.describe(values or {})})")
        if self.choices is not None:
            return self._check_choice(name, value)
        if not self.numeric:
            return value
        if self.integer:
            out = self._check_integer(name, value)
        else:
            out = self._check_real(name, value)
        high = self.high_value(values)
        if high is not None and (out >= high if self.high_strict else out > high):
            unit = f" {self.unit}" if self.unit else ""
            formula = f"{self.high_text} = " if self.high_text else ""
            why = f" ({self.high_why})" if self.high_why else ""
            raise ValueError(f"{name}={out:g}: {self.what or 'the value'} must be "
                             f"{'below' if self.high_strict else 'at most'} "
                             f"{formula}{_num(high)}{unit}{why}")
        return out

    def _alternative(self) -> str:
        return f", or None ({self.none})" if self.none is not None else ""

    def _check_choice(self, name: str, value):
        def same_kind(c) -> bool:
            if isinstance(c, bool):
                return isinstance(value, bool | np.bool_)
            if isinstance(c, str):
                return isinstance(value, str)
            return isinstance(value, numbers.Number) and not isinstance(value, bool | np.bool_)

        for c in self.choices:
            if same_kind(c) and value == c:
                return c
        if all(isinstance(c, str) for c in self.choices):  # the form the solvers' checks use
            raise ValueError(f"{name}={value!r}: unknown; must be one of "
                             f"{', '.join(self.choices)}{self._alternative()}")
        vals = [_choice(c) for c in self.choices]
        listed = " or ".join(vals) if len(vals) <= 2 else "one of " + ", ".join(vals)
        what = f" ({self.text})" if self.text else ""
        raise ValueError(f"{name}={value!r}: must be {listed}{what}{self._alternative()}")

    def _check_real(self, name: str, value) -> float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
        ok = ok and math.isfinite(value)
        if ok and self.low is not None:
            ok = value > self.low if self.low_strict else value >= self.low
        if not ok:
            bound = self._bounds(None)
            unit = f" ({self.unit})" if self.unit else ""
            raise ValueError(f"{name}={value!r}: {self.what or 'the value'} must be a finite "
                             f"number{' ' + bound if bound else ''}{unit}{self._alternative()}")
        return float(value)

    def _check_integer(self, name: str, value) -> int:
        low = self.low
        if low is not None:
            low = math.floor(low) + 1 if self.low_strict else math.ceil(low)
        ok = (isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
              and math.isfinite(value) and int(value) == value)
        if ok and low is not None:
            ok = value >= low
        if not ok:
            bound = f" >= {low}" if low is not None else ""
            raise ValueError(f"{name}={value!r}: {self.what or 'the value'} must be an "
                             f"integer{bound}{self._alternative()}")
        return int(value)


def ranged(default, **range_fields):
    """A dataclass field with ``default`` and its ``Range`` (``range_fields``) as metadata."""
    return dataclasses.field(default=default, metadata={RANGE_KEY: Range(**range_fields)})


def field_range(config_class: type, name: str) -> Range | None:
    """The ``Range`` that the field ``name`` of the dataclass ``config_class`` declares
    (None where it declares none, or has no such field)."""
    for f in dataclasses.fields(config_class):
        if f.name == name:
            return f.metadata.get(RANGE_KEY)
    return None


def config_ranges(config_class: type) -> dict[str, Range]:
    """{field name: Range} of every field of ``config_class`` that declares one."""
    return {f.name: f.metadata[RANGE_KEY] for f in dataclasses.fields(config_class)
            if RANGE_KEY in f.metadata}


def check_field(config, name: str, value=dataclasses.MISSING):
    """``Range.check`` of the field ``name`` of the configuration ``config`` (a dataclass
    instance; ``value``: default the field's own), the other fields as the values an upper
    bound reads."""
    rng = field_range(type(config), name)
    if rng is None:
        raise KeyError(f"{type(config).__name__}.{name}: declares no range")
    value = getattr(config, name) if value is dataclasses.MISSING else value
    return rng.check(name, value, dataclasses.asdict(config))


__all__ = ["RANGE_KEY", "Range", "check_field", "config_ranges", "field_range", "ranged"]
