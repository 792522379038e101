"""models.json: read into an ``analysis.models.ModelSet``, write atomically.

``load_models(path=None)``: None gives the published constants
(``data/models/droplet-2013.json``); a file written by ``droplet-rig fit`` loads
through ``ModelSet.from_dict``, its extra keys ("fit", "provenance",
"stand_ins", "noise_detail", ...) kept in ``ModelSet.extra``. A bad file (not
JSON, NaN, unknown family, missing keys) is an InputError naming the problem.

``save_models(models, path, force=False)``: a ModelSet, a FitReport or a dict;
checked by loading it back, written to a temporary file beside the target and
renamed; an existing file is kept unless ``force``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from analysis.errors import InputError
from analysis.models import ModelSet


def load_models(path: str | Path | None = None) -> ModelSet:
    """The ModelSet in ``path`` (None: the published Droplet constants)."""
    return ModelSet.load(path)


def _plain(obj):
    """JSON-ready: numpy scalars and arrays to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_plain(v) for v in obj.tolist()]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


_CORE_KEYS = ("platform", "sensor", "emitter", "amplitude", "noise", "observation", "adc_ceiling", "units")


def models_dict(models) -> dict:
    """The models.json content of a ModelSet, a FitReport (``.models``) or a dict."""
    if hasattr(models, "models") and isinstance(models.models, ModelSet):
        models = models.models
    if isinstance(models, ModelSet):
        d = models.to_dict()
    elif isinstance(models, dict):
        d = dict(models)
    else:
        raise InputError(f"cannot save {type(models).__name__} as models")
    core = {k: d[k] for k in _CORE_KEYS if k in d}
    try:
        json.dumps(core, allow_nan=False, default=_plain)
    except ValueError:
        raise InputError("models: a model parameter is NaN or infinite") from None
    out = _plain(d)
    ModelSet.from_dict(out, "models")   # refuse to write what cannot be read back
    return out


def save_models(models, path: str | Path, force: bool = False) -> Path:
    """Write models.json atomically; an existing file is an InputError unless ``force``."""
    p = Path(path)
    d = models_dict(models)
    if p.exists() and not force:
        raise InputError(f"{p} exists (use --force to overwrite)")
    if p.exists() and p.is_dir():
        raise InputError(f"{p} is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{parent}: no such directory")
    text = json.dumps(d, indent=2, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        if force:
            os.replace(tmp, p)
        else:
            try:
                os.link(tmp, p)          # fails if the file appeared meanwhile
            except FileExistsError:
                raise InputError(f"{p} exists (use --force to overwrite)") from None
            except OSError:
                os.replace(tmp, p)       # no hard links on this file system
    finally:
        Path(tmp).unlink(missing_ok=True)
    return p
