"""One checker for a declared value: type, finiteness, range, oddness, choices.

Used by :mod:`spotcli.settings` (detection/camera settings) and by
:class:`spotcli.centroid.registry.Param` (method parameters), so a range is
declared once and checked in one place. Errors are
:class:`spotcli.errors.ParameterError` naming the parameter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spotcli.errors import ParameterError


@dataclass(frozen=True)
class Bounds:
    """What a value may be. ``low``/``high`` are inclusive unless ``*_open``;
    ``finite`` refuses NaN and ±inf; ``odd`` asks for an odd integer;
    ``choices`` lists the allowed values; ``nullable`` allows ``None``."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    odd: bool = False
    finite: bool = True
    choices: tuple | None = None
    nullable: bool = False

    def describe(self) -> str:
        """``> 0``, ``in [0, 1]``, ``odd``, ``one of a, b`` ... for help texts."""
        parts = []
        if self.choices is not None:
            parts.append("one of " + ", ".join(map(str, self.choices)))
        if self.low is not None and self.high is not None:
            lo = "(" if self.low_open else "["
            hi = ")" if self.high_open else "]"
            parts.append(f"in {lo}{self.low:g}, {self.high:g}{hi}")
        elif self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        elif self.high is not None:
            parts.append(f"{'<' if self.high_open else '<='} {self.high:g}")
        if self.odd:
            parts.append("odd")
        return ", ".join(parts)


def _kind(type_: type) -> str:
    return {bool: "true/false", int: "an integer", float: "a number", str: "a string"}.get(
        type_, type_.__name__
    )


def coerce(name: str, value, type_: type, bounds: Bounds = Bounds()):
    """``value`` converted to ``type_`` and checked against ``bounds``.

    Strings are parsed (``"5"`` → 5, ``"true"`` → True); an integral float is
    accepted for an int. Raises :class:`ParameterError` ``(name, problem)``.
    """
    if value is None:
        if bounds.nullable:
            return None
        raise ParameterError(name, "a value is required")
    v = _convert(name, value, type_)
    if bounds.choices is not None:
        if v not in bounds.choices:
            raise ParameterError(
                name, f"must be one of {', '.join(map(str, bounds.choices))}, got '{value}'"
            )
        return v
    if type_ in (int, float):
        if bounds.finite and not math.isfinite(v):
            raise ParameterError(name, f"must be a finite number, got {_show(value)}")
        if bounds.low is not None and (v <= bounds.low if bounds.low_open else v < bounds.low):
            raise ParameterError(name, f"must be {_side(bounds, 'low')}, got {_show(value)}")
        if bounds.high is not None and (v >= bounds.high if bounds.high_open else v > bounds.high):
            raise ParameterError(name, f"must be {_side(bounds, 'high')}, got {_show(value)}")
        if bounds.odd and v % 2 == 0:
            raise ParameterError(name, f"must be odd, got {_show(value)}")
    return v


def _show(value) -> str:
    """A value as the user would type it: ``2`` not ``2.0``, ``nan``, ``1e+308``."""
    if isinstance(value, float):
        return f"{value:g}" if value == value and abs(value) != float("inf") else str(value)
    return str(value)


def _side(b: Bounds, which: str) -> str:
    if b.low is not None and b.high is not None:
        return b.describe().split(", odd")[0]
    if which == "low":
        return f"{'>' if b.low_open else '>='} {b.low:g}"
    return f"{'<' if b.high_open else '<='} {b.high:g}"


def _convert(name: str, value, type_: type):
    if type_ is bool:
        if isinstance(value, bool):
            return value
        low = str(value).strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ParameterError(name, f"expects true/false, got '{value}'")
    if type_ is int:
        if isinstance(value, bool):
            raise ParameterError(name, f"expects an integer, got '{value}'")
        if isinstance(value, float):
            if not value.is_integer():
                raise ParameterError(name, f"expects an integer, got {_show(value)}")
            return int(value)
        try:
            return int(str(value).strip()) if isinstance(value, str) else int(value)
        except (TypeError, ValueError):
            raise ParameterError(name, f"expects an integer, got '{value}'") from None
    if type_ is float:
        if isinstance(value, bool):
            raise ParameterError(name, f"expects a number, got '{value}'")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ParameterError(name, f"expects a number, got '{value}'") from None
    if type_ is str:
        return str(value)
    try:
        return type_(value)
    except (TypeError, ValueError):
        raise ParameterError(name, f"expects {_kind(type_)}, got '{value}'") from None
