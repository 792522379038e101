"""One JSON sanitiser: numpy scalars and arrays, paths, frames and NaN made JSON-ready."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["json_safe"]


def json_safe(x: Any) -> Any:
    """``x`` with every value JSON can hold: non-finite floats become None (null).

    Mappings (keys as str), lists, tuples and arrays recurse; numpy scalars become
    Python ones; a pandas DataFrame becomes a list of records; an object with
    ``to_dict()`` is converted through it; a path becomes its string; anything
    else becomes ``str(x)``.
    """
    if x is None or isinstance(x, str):
        return x
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        f = float(x)
        return f if math.isfinite(f) else None
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return [json_safe(v) for v in x.tolist()]
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "to_dict") and hasattr(x, "columns"):       # a pandas DataFrame
        return [json_safe(r) for r in x.to_dict(orient="records")]
    if hasattr(x, "to_dict"):
        return json_safe(x.to_dict())
    return str(x)
