"""The values a user types or passes, checked once for both entry points: the command line's argparse types
(:func:`parser`) and :mod:`uniada_sim.api`'s keywords (:func:`checked`) use the same :class:`Check`, so a
value refused on one is refused on the other with the same expectation, in one line.

>>> checked(LEVELS, 2, "eps")
2.0
>>> checked(COUNT, 0, "episodes")
Traceback (most recent call last):
...
uniada_sim.inputs.InputError: episodes = 0: expected a whole number from 1 to 100000
>>> parser(SEED)("-5")
Traceback (most recent call last):
...
argparse.ArgumentTypeError: '-5': expected a whole number from 0 to 2147483647
"""
from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass
from typing import Any, Callable

from uniada_sim.errors import UserError

#: the largest count a flag takes: counts are checked before anything is allocated for them
MAX_COUNT = 100_000
#: the largest seed: episode seeds are seed + i, and numpy / gymnasium take seeds below 2**32
MAX_SEED = 2**31 - 1


class InputError(ValueError, UserError):
    """A value a user gave is outside what the tool takes."""


@dataclass(frozen=True)
class Check:
    """What one kind of value must be: its type, the test, and the words of the refusal."""
    kind: type
    ok: Callable[[Any], bool]
    expected: str


COUNT = Check(int, lambda v: 1 <= v <= MAX_COUNT, f"a whole number from 1 to {MAX_COUNT}")
SEED = Check(int, lambda v: 0 <= v <= MAX_SEED, f"a whole number from 0 to {MAX_SEED}")
#: an L-inf bound or noise amplitude in pixel levels out of 255 (nan refused)
LEVELS = Check(float, lambda v: 0 < v <= 255, "pixel levels out of 255 in (0, 255]")
NON_NEGATIVE = Check(float, lambda v: 0 <= v < math.inf, "a finite number >= 0")
ARTIFACTS = Check(int, lambda v: 1 <= v <= 9, "a whole number from 1 to 9")
#: compare's --artifacts (one report; sweep and bench take at most 9)
COMPARE_ARTIFACTS = Check(int, lambda v: 1 <= v <= 99, "a whole number from 1 to 99")


def _convert(check: Check, value):
    """``value`` as ``check.kind``, or None: no bool for a number, no fraction for a whole number, no text."""
    if isinstance(value, bool) or isinstance(value, (str, bytes)) and check.kind is not str:
        return None
    if check.kind is int:
        if isinstance(value, float) and value.is_integer():
            return int(value)
        return value if isinstance(value, int) else None
    if check.kind is float:
        return float(value) if isinstance(value, (int, float)) else None
    return value if isinstance(value, check.kind) else None


def checked(check: Check, value, name: str):
    """``value`` (a Python value given to the API as keyword ``name``) as ``check`` wants it, or an
    :class:`InputError` naming the keyword, the value and what is expected."""
    v = _convert(check, value)
    if v is None or not check.ok(v):
        raise InputError(f"{name} = {value!r}: expected {check.expected}")
    return v


def checked_list(check: Check, values, name: str) -> list:
    """A sequence of values (not one bare value or a string where a list goes), each as :func:`checked`."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise InputError(f"{name} = {values!r}: expected a list of {check.expected}")
    out = [checked(check, v, f"{name}[{i}]") for i, v in enumerate(values)]
    if not out:
        raise InputError(f"{name} = {values!r}: expected at least one value")
    return out


def names(values, name: str, known=None) -> list[str]:
    """A list of names (conditions, methods, victims): not a bare string, each a non-empty string; with
    ``known``, each one of them (a name in another case is refused with the name it matches)."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise InputError(f"{name} = {values!r}: expected a list of names, e.g. [{values!r}]")
    out = list(values)
    for i, v in enumerate(out):
        if not isinstance(v, str) or not v.strip():
            raise InputError(f"{name}[{i}] = {v!r}: expected a name")
        if known is not None and v not in known:
            near = next((k for k in known if k.lower() == v.lower()), None)
            raise InputError(f"{name}[{i}] = {v!r}: expected one of {', '.join(sorted(known))}"
                             + (f" (names are lower case: {near!r})" if near else ""))
    if not out:
        raise InputError(f"{name} = {values!r}: expected at least one name")
    return out


def parser(check: Check):
    """An argparse type for ``check``: the text converted and tested, else one line naming it."""
    def parse(text: str):
        try:
            v = check.kind(text)
        except ValueError:
            v = None
        if v is None or not check.ok(v):
            raise argparse.ArgumentTypeError(f"{text!r}: expected {check.expected}")
        return v
    parse.__name__ = check.expected
    return parse


def path_like(value, name: str, optional: bool = False):
    """A file or folder path (``str`` or ``os.PathLike``), not empty and without a NUL byte; None when
    ``optional``."""
    if value is None and optional:
        return None
    if not isinstance(value, (str, os.PathLike)) or isinstance(value, bytes):
        raise InputError(f"{name} = {value!r}: expected a path (str or pathlib.Path)")
    text = os.fspath(value)
    if not str(text).strip():
        raise InputError(f"{name} = {value!r}: expected a path, not an empty string")
    if "\x00" in str(text):
        raise InputError(f"{name} = {value!r}: a path holds no NUL byte (\\x00)")
    return value


def mapping(value, name: str):
    """A dict (or None for none), e.g. an attack's hyperparameters."""
    if value is not None and not isinstance(value, dict):
        raise InputError(f"{name} = {value!r}: expected a dict of name -> value")
    return value
