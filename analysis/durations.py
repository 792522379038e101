"""One duration formatter for every command and the report."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["format_duration"]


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
