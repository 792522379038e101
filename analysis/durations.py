"""Durations: one formatter for every command and the report, and one parser for every
command-line budget."""

from __future__ import annotations

import math
import re
from typing import Any

from analysis.errors import InputError

__all__ = ["format_duration", "parse_duration"]


def format_duration(seconds: Any) -> str:
    """``2 h 05 min 03 s``, ``3 min 04 s`` or ``12.3 s``; ``inf`` for infinity; None or NaN
    (or a non-number) as an en dash."""
    try:
        s = float(seconds)
    except (TypeError, ValueError):
        return "\u2013"
    if math.isnan(s):
        return "\u2013"
    if math.isinf(s):
        return "inf" if s > 0 else "-inf"
    sign = "-" if s < 0 else ""
    s = abs(s)
    if s < 59.95:
        return f"{sign}{s:.1f} s"
    whole = int(round(s))
    h, rem = divmod(whole, 3600)
    m, sec = divmod(rem, 60)
    if h:
        return f"{sign}{h} h {m:02d} min {sec:02d} s"
    return f"{sign}{m} min {sec:02d} s"


_DURATION = re.compile(r"^(?:(\d+(?:\.\d+)?)h)?(?:(\d+(?:\.\d+)?)m)?(?:(\d+(?:\.\d+)?)s)?$")


def parse_duration(text: str, option: str = "--budget") -> float:
    """``45m``, ``2h``, ``1h30m``, ``5400s`` (or plain seconds) -> seconds (> 0); an error
    names ``option``, the command-line option it came from."""
    t = str(text).strip().lower().replace(" ", "")
    m = _DURATION.match(t)
    if t and re.fullmatch(r"\d+(?:\.\d+)?", t):
        v = float(t)
    elif t and m and any(m.groups()):
        h, mi, s = (float(g) if g else 0.0 for g in m.groups())
        v = 3600 * h + 60 * mi + s
    else:
        raise InputError(f"{option}: expected a duration such as 45m, 2h, 1h30m or 5400s, "
                         f"got {text!r}")
    if not v > 0:
        raise InputError(f"{option}: must be > 0, got {text!r}")
    return v
