"""Type tests behind the argument checks: a value from a config may be anything, so every
check tests the type first and a bad value gives a ValueError naming its key, never a
TypeError from arithmetic on a string."""
from __future__ import annotations

import math
import numbers

__all__ = ["is_real", "is_int", "is_list", "reals", "number"]


def is_real(v) -> bool:
    """A finite real number, not a bool (an int beyond the float range is not finite)."""
    try:
        return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
    except OverflowError:
        return False


def is_int(v, low: int = 0, high: int = 2 ** 31) -> bool:
    """A whole number (an int or an integral float) in [low, high)."""
    return is_real(v) and float(v).is_integer() and low <= v < high


def is_list(v, n: int | None = None) -> bool:
    """A list-like (not a string) of length ``n`` (any length when None)."""
    return (not isinstance(v, (str, bytes)) and hasattr(v, "__len__") and hasattr(v, "__iter__")
            and (n is None or len(v) == n))


def reals(v, n: int | None = None) -> bool:
    """A list-like of ``n`` finite real numbers."""
    return is_list(v, n) and all(map(is_real, v))


def number(key: str, v, low: float | None = None, *, strict: bool = False, none: bool = False,
           error: type[Exception] = ValueError) -> float | None:
    """``float(v)`` for a finite number ``>= low`` (``> low`` when strict; None passes when
    ``none``), else ``error`` naming ``key``."""
    if v is None and none:
        return None
    if not (is_real(v) and (low is None or (v > low if strict else v >= low))):
        rel = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        raise error(f"{key} must be a finite number{rel}{' (or null)' if none else ''}, got {v!r}")
    return float(v)
