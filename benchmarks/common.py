"""Benchmark helpers: one core, best-of-k timing, a results table and a JSON file."""

from __future__ import annotations

import os

# one core for numpy's BLAS before numpy is imported anywhere (the targets are per core)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402


def best_time(func, repeat: int = 3, min_time: float = 0.0) -> float:
    """The best wall time (s) of ``repeat`` calls (each repeated until ``min_time`` passes)."""
    best = float("inf")
    for _ in range(repeat):
        calls, t0 = 0, time.perf_counter()
        while True:
            func()
            calls += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_time:
                break
        best = min(best, elapsed / calls)
    return best


@dataclass
class Figure:
    """One measured number, with its target and the baseline it was measured beside."""

    name: str
    value: float
    unit: str
    target: str = ""
    passed: bool | None = None
    note: str = ""


@dataclass
class Results:
    figures: list[Figure] = field(default_factory=list)
    machine: dict = field(default_factory=lambda: {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    })

    def add(self, *args, **kwargs) -> Figure:
        f = Figure(*args, **kwargs)
        self.figures.append(f)
        print(self.row(f), flush=True)
        return f

    @staticmethod
    def row(f: Figure) -> str:
        mark = {True: "ok  ", False: "MISS", None: "    "}[f.passed]
        return f"{mark} {f.name:<58} {f.value:>14.6g} {f.unit:<14} {f.target:<16} {f.note}"

    def write(self, path: str) -> None:
        with open(path, "w") as fh:
            json.dump({"machine": self.machine, "figures": [asdict(f) for f in self.figures]},
                      fh, indent=2)
