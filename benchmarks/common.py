"""Benchmark helpers: one core, best-of-k timing, a results table and a JSON file."""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from analysis.files import write_atomic
from analysis.jsonsafe import json_safe

_BLAS_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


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


def loglog_slope(sizes, seconds) -> float:
    """The log-log slope of time against size: 1.0 is linear, below 1 means a fixed per-call
    cost still shows at the small sizes."""
    return float(np.polyfit(np.log(np.asarray(sizes, float)), np.log(np.asarray(seconds, float)), 1)[0])


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (else platform.processor())."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (others' work on a shared machine skews wall times)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def blas_info() -> list[dict]:
    """The BLAS libraries numpy and scipy loaded (threadpoolctl): library, version, threads."""
    import numpy  # noqa: F401  (loads numpy's BLAS)
    import scipy.linalg  # noqa: F401  (and scipy's)
    from threadpoolctl import threadpool_info

    return [{k: i.get(k) for k in ("internal_api", "version", "num_threads", "threading_layer")}
            for i in threadpool_info() if i.get("user_api") == "blas"]


def machine_info() -> dict:
    import numpy

    return {
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "machine": platform.machine(),
        "cpu_model": cpu_model(),
        "cpus": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        # set by the environment, not by us: recorded, never changed
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE", "(not set)"),
        # the environment's threading (the benchmarks limit BLAS with threadpoolctl instead)
        "blas_threads_env": {v: os.environ.get(v) for v in _BLAS_VARS},
        "blas": blas_info(),
        "load_average_at_start": load_average(),
    }


@dataclass
class Results:
    figures: list[Figure] = field(default_factory=list)
    machine: dict = field(default_factory=machine_info)

    def add(self, *args, **kwargs) -> Figure:
        f = Figure(*args, **kwargs)
        self.figures.append(f)
        print(self.row(f), flush=True)
        return f

    @staticmethod
    def row(f: Figure) -> str:
        mark = {True: "ok  ", False: "MISS", None: "    "}[f.passed]
        return f"{mark} {f.name:<58} {f.value:>14.6g} {f.unit:<14} {f.target:<16} {f.note}"

    def write(self, path: str, command: str = "") -> None:
        machine = {**self.machine, "load_average_at_end": load_average()}
        write_atomic(path, json.dumps(json_safe({"command": command, "machine": machine,
                                                 "figures": [asdict(f) for f in self.figures]}),
                                      indent=2) + "\n")
