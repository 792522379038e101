"""Reading a user's TOML file (rig configuration, grid plan) with one-line errors."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Callable, TypeVar

from analysis.errors import InputError

T = TypeVar("T")


def load_toml(path: str | Path, what: str, parse: Callable[[dict[str, Any]], T]) -> T:
    """Read ``path`` as TOML and ``parse`` it; every failure an InputError naming the file
    (``what`` says what kind of file, e.g. "grid file")."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(f"{p}: no such {what}") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        return parse(data)
    except InputError as exc:
        raise InputError(f"{p}: {exc}") from None
