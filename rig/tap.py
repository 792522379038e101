"""Checking a run against an emulator's tap: was every accepted matrix one the Droplet sent?

``firmware_sim.start_emulator(tap=DIR)`` records what each device sent before faults
(tests and benchmarks only; the host never reads it). These helpers read the Droplet's
result lines from it and compare them, in order, with the matrices a run accepted.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable, Sequence

import pandas as pd

from rig.droplet import parse_result_line, strip_checksum
from rig.runstore import INTENSITY_COLUMNS

__all__ = ["sent_matrices", "accepted_matrices", "is_subsequence"]

_CK = re.compile(rb" \*[0-9A-F]{8}$")
#: What the 264557f console prints without a line end, so it leads the next line.
_GLUED = re.compile(rb"^(?:#ERR[123]#|ERROR: RNB request failed\. Not ok to send\.)+")


def sent_matrices(tap: str | Path) -> list[tuple[int, ...]]:
    """Every result line the Droplet emulator sent (before faults), in order, as L[s, e] tuples."""
    out = []
    for line in re.split(rb"[\r\n]+", (Path(tap) / "droplet.tap").read_bytes()):
        line = _GLUED.sub(b"", line)
        if line.startswith(b"{Range"):
            body = strip_checksum(line) if _CK.search(line) else line
            out.append(tuple(parse_result_line(body).L.reshape(-1).tolist()))
    return out


def accepted_matrices(df: pd.DataFrame) -> list[tuple[int, ...]]:
    """The ok rows' matrices in the order they arrived (t_wall_s, then point and repeat)."""
    ok = df[df.status == "ok"].sort_values(["t_wall_s", "point", "repeat"], kind="stable")
    return [tuple(int(v) for v in r) for r in ok[INTENSITY_COLUMNS].to_numpy().tolist()]


def is_subsequence(accepted: Iterable[Sequence[int]], sent: Iterable[Sequence[int]]) -> bool:
    """Whether `accepted` appears in `sent` in order (each accepted matrix was sent, none twice)."""
    it = iter(sent)
    return all(any(a == s for s in it) for a in accepted)
