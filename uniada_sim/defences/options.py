"""A defence's options: their schema (:class:`Option`) and the one parser of a spec term's ``?key=value&...``."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from uniada_sim.errors import UserError


class DefenceError(ValueError, UserError):
    """A defence term of a victim spec names no defence, or an option out of range."""


@dataclass(frozen=True)
class Option:
    """One option of a defence: its type, default and inclusive range (or choices)."""
    type: type
    default: Any
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    odd: bool = False


def parse_options(cls, query: str, where: str) -> dict[str, Any]:
    """``quality=75&bpda=none`` -> {"quality": 75, "bpda": "none"}, every key and value checked."""
    values = {k: o.default for k, o in cls.OPTIONS.items()}
    seen: set[str] = set()
    for item in filter(None, query.split("&")):
        key, sep, text = item.partition("=")
        if key in seen:
            raise DefenceError(f"{where}: option {key!r} given twice; give each option once")
        seen.add(key)
        if not text.isascii():  # int("７５") is 75: only what the user can see as ASCII digits
            kind = "an integer" if getattr(cls.OPTIONS.get(key), "type", None) is int else "a value"
            raise DefenceError(f"{where}: option {key}={text!r}: expected {kind} in ASCII characters")
        opt = cls.OPTIONS.get(key)
        if opt is None or not sep:
            raise DefenceError(f"{where}: {'unknown option ' + repr(key) if opt is None else repr(item) + ' has no value'}"
                               f"; expected {', '.join(f'{k}=' for k in cls.OPTIONS)}")
        try:
            value = opt.type(text)
        except ValueError:
            raise DefenceError(f"{where}: option {key}={text!r} is not {'an integer' if opt.type is int else 'a number'}") from None
        if opt.choices and value not in opt.choices:
            raise DefenceError(f"{where}: option {key}={text!r}: expected one of {', '.join(opt.choices)}")
        if opt.type in (int, float) and (not math.isfinite(value) or (opt.low is not None and value < opt.low)
                                         or (opt.high is not None and value > opt.high) or (opt.odd and value % 2 == 0)):
            raise DefenceError(f"{where}: option {key}={text!r}: expected "
                               f"{'an odd integer' if opt.odd else 'an integer' if opt.type is int else 'a number'} in [{opt.low:g}, {opt.high:g}]")
        values[key] = value
    return values
