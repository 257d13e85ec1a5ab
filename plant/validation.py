"""The one validation vocabulary of cltune: checks that name the field and the rule.

Every check takes the field's name first (``"spec.band"``, ``"n_modes"``) and the value, and
returns the value in its canonical Python type or raises :class:`~plant.errors.ConfigError`
with a one-line message ``"<field>: <rule>, got <value>"``. Booleans are never numbers here;
numpy scalars are accepted wherever Python numbers are; an integer too large for a float
(``10**400``) is not a real number but is refused as not finite. The value in a message is
shortened (long strings, deep or long containers, huge integers). Library code names fields;
only the command line translates a field into its flag.
"""

from __future__ import annotations

import difflib
import math
import reprlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from plant.errors import ConfigError

__all__ = [
    "choice",
    "did_you_mean",
    "finite_array",
    "is_real",
    "is_whole",
    "positive",
    "probability",
    "real",
    "shown",
    "whole",
]

_SHORT = reprlib.Repr()
_SHORT.maxstring = _SHORT.maxother = 60
_SHORT.maxlevel = 3
_SHORT.maxlist = _SHORT.maxtuple = _SHORT.maxdict = 6
_DIGITS_PER_BIT = math.log10(2.0)


def is_real(value: Any) -> bool:
    """True for an int, float or numpy real scalar that is not a bool and that a float can
    hold (an integer of 400 digits is not: ``float()`` of it overflows)."""
    if isinstance(value, bool | np.bool_):
        return False
    if isinstance(value, int):
        return _fits_float(value)
    return isinstance(value, float | np.integer | np.floating)


def _fits_float(value: int) -> bool:
    try:
        float(value)
    except OverflowError:
        return False
    return True


def shown(value: Any) -> str:
    """``value`` as a one-line message shows it: its repr, shortened (at most about 60
    characters of a string, 3 levels and 6 items of a container), and an integer too large
    for a float as ``an integer of N digits``."""
    if isinstance(value, int) and not isinstance(value, bool) and not _fits_float(value):
        digits = int(value.bit_length() * _DIGITS_PER_BIT) + 1  # str() refuses > 4300 digits
        return f"an integer of about {digits} digits"
    return _SHORT.repr(value)


def is_whole(value: Any) -> bool:
    """True for an int or numpy integer scalar that is not a bool."""
    return not isinstance(value, bool | np.bool_) and isinstance(value, int | np.integer)


def real(
    field: str,
    value: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """A finite real number in [lo, hi] (``lo_open``/``hi_open`` exclude the end)."""
    rule = _rule(lo, hi, lo_open, hi_open)
    if not is_real(value):
        if is_whole(value):  # an integer too large for a float
            raise ConfigError(f"{field}: must be finite{rule}, got {shown(value)}")
        kind = type(value).__name__
        raise ConfigError(f"{field}: expected a real number, got {shown(value)} ({kind})")
    number = float(value)
    too_low = lo is not None and (number < lo or (lo_open and number == lo))
    too_high = hi is not None and (number > hi or (hi_open and number == hi))
    if not math.isfinite(number) or too_low or too_high:
        raise ConfigError(f"{field}: must be finite{rule}, got {shown(value)}")
    return number


def _rule(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    """' and > 0', ' and in [0, 0.9]', or '' (no bound)."""
    if lo is not None and hi is not None:
        return f" and in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f" and {'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f" and {'<' if hi_open else '<='} {hi:g}"
    return ""


def positive(field: str, value: Any) -> float:
    """A finite real number > 0."""
    return real(field, value, lo=0.0, lo_open=True)


def probability(field: str, value: Any) -> float:
    """A probability strictly between 0 and 1."""
    return real(field, value, lo=0.0, hi=1.0, lo_open=True, hi_open=True)


def whole(field: str, value: Any, *, lo: int | None = None, hi: int | None = None) -> int:
    """A whole number in [lo, hi]."""
    in_range = is_whole(value) and (lo is None or value >= lo) and (hi is None or value <= hi)
    if not in_range:
        if lo is not None and hi is not None:
            rule = f" between {lo} and {hi}"
        else:
            rule = f" >= {lo}" if lo is not None else (f" <= {hi}" if hi is not None else "")
        raise ConfigError(f"{field}: expected a whole number{rule}, got {shown(value)}")
    return int(value)


def did_you_mean(names: Sequence[Any], known: Sequence[str]) -> str:
    """``"; did you mean epsilon?"`` for the first of ``names`` with a close match in
    ``known`` (:func:`difflib.get_close_matches`), else ''; appended to an unknown-key
    message so a misspelt key names the one it was meant to be."""
    for name in names:
        close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1)
        if close:
            return f"; did you mean {close[0]}?"
    return ""


def choice(field: str, value: Any, choices: Sequence[str]) -> str:
    """One of the names in ``choices``."""
    if not isinstance(value, str) or value not in choices:
        hint = did_you_mean([value], choices) if isinstance(value, str) else ""
        raise ConfigError(
            f"{field}: expected one of {', '.join(choices)}, got {shown(value)}{hint}"
        )
    return value


def finite_array(field: str, value: Any, *, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A float array of finite numbers (of ``shape`` when given)."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise ConfigError(
            f"{field}: expected an array of real numbers, got {shown(value)}"
        ) from None
    if shape is not None and array.shape != shape:
        raise ConfigError(f"{field}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ConfigError(f"{field}: every entry must be finite, got {shown(value)}")
    return array
