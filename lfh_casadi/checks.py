"""Checks of numbers at the boundaries (settings, messages, device data): raise, never assert.

Every package validates its settings dataclasses and inputs with these, so a
wrong value gets the same message wherever it is caught.

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Rates:
...     rate_hz: float = 10.0
...     def __post_init__(self) -> None:
...         require_positive(self, "rate_hz")
>>> Rates(-1.0)
Traceback (most recent call last):
...
lfh_casadi.errors.ValidationError: rate_hz: expected a finite number > 0, got -1.0
"""

from __future__ import annotations

import math

from lfh_casadi.errors import ValidationError


def require_positive(settings: object, *names: str, allow_zero: bool = False) -> None:
    """Raise unless each named field of ``settings`` is a finite number > 0 (>= 0 if allowed).

    Parameters
    ----------
    settings
        The object whose attributes are checked (a settings dataclass).
    *names
        The attribute names; ``None`` values are skipped (an optional setting).
    allow_zero
        Accept 0 as well.

    Raises
    ------
    ValidationError
        Naming the first field that is a bool, not a number, not finite, or
        out of range, with the value received.
    """
    for name in names:
        v = getattr(settings, name)
        if v is None:
            continue
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and (
            v >= 0 if allow_zero else v > 0)
        if not ok:
            bound = ">= 0" if allow_zero else "> 0"
            raise ValidationError(name, f"expected a finite number {bound}, got {v!r}")


def finite_number(name: str, value: object, lo: float | None = None,
                  lo_open: bool = False) -> float:
    """Return ``value`` as a finite float, at least (or above, ``lo_open``) ``lo`` if given.

    Raises
    ------
    ValidationError
        Naming ``name``, if ``value`` is not a number, not finite or out of range.
    """
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValidationError(name, f"expected a number, got {value!r}") from exc
    if not math.isfinite(x) or (lo is not None and (x < lo or (lo_open and x == lo))):
        bound = "" if lo is None else f" {'>' if lo_open else '>='} {lo}"
        raise ValidationError(name, f"expected a finite number{bound}, got {value!r}")
    return x
