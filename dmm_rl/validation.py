"""Argument checks shared by every public constructor: one wording, one place.

A bool is never a number here (``True`` is an ``int`` to Python, never a count or a weight to a user).
Each check returns the value as the type it checked, or raises a ``ValueError`` that names the owner, the
argument, what it must be and what it got.
"""

from __future__ import annotations

import math
from typing import Any


def is_number(value: Any) -> bool:
    """An ``int`` or ``float`` that is not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def integer(value: Any, name: str, owner: str, minimum: int = 1) -> int:
    """``value`` as an int ``>= minimum`` (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        wanted = "a positive int" if minimum == 1 else f"an int >= {minimum}"
        raise ValueError(f"{owner}: {name} must be {wanted}, got {value!r}.")
    return value


def number(
    value: Any,
    name: str,
    owner: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
) -> float:
    """``value`` as a finite float within the bounds given (``> gt`` or ``>= ge``, and ``<= le``)."""
    low = gt if gt is not None else ge
    ok = is_number(value) and math.isfinite(value)
    ok = ok and (gt is None or value > gt) and (ge is None or value >= ge) and (le is None or value <= le)
    if not ok:
        if le is not None:
            wanted = f"a number in {'(' if gt is not None else '['}{low:g}, {le:g}]"
        elif low is not None:
            wanted = f"a finite number {'>' if gt is not None else '>='} {low:g}"
        else:
            wanted = "a finite number"
        raise ValueError(f"{owner}: {name} must be {wanted}, got {value!r}.")
    return float(value)


def one_of(value: Any, name: str, owner: str, choices: tuple) -> Any:
    """``value`` if it is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{owner}: {name} must be one of {choices}, got {value!r}.")
    return value
