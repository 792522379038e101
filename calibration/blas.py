"""Run the fit with one BLAS thread: its cost is SVDs of tall, narrow Jacobians, where extra
OpenBLAS threads only contend (about 5x slower on a loaded 2-core machine).

``one_blas_thread()`` is a context manager that sets the thread count of every OpenBLAS
copy numpy and scipy have loaded (found in /proc/self/maps, called through ctypes) and
restores it afterwards. Where that is not possible it does nothing.
"""

from __future__ import annotations

import ctypes
from contextlib import contextmanager
from pathlib import Path

_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_", "openblas_set_num_threads")
_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
            "openblas_get_num_threads64_", "openblas_get_num_threads")


def _loaded_openblas() -> list[tuple]:
    """(get, set) function pairs of the OpenBLAS libraries mapped into this process."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    paths = sorted({line.split()[-1] for line in maps.splitlines()
                    if "openblas" in line.lower() and line.split()[-1].startswith("/")})
    out = []
    for p in paths:
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        get = next((getattr(lib, n) for n in _GETTERS if hasattr(lib, n)), None)
        put = next((getattr(lib, n) for n in _SETTERS if hasattr(lib, n)), None)
        if get is not None and put is not None:
            get.restype = ctypes.c_int
            put.argtypes = [ctypes.c_int]
            out.append((get, put))
    return out


@contextmanager
def one_blas_thread():
    """Within the block, every loaded OpenBLAS uses one thread."""
    libs = _loaded_openblas()
    saved = []
    for get, put in libs:
        try:
            saved.append((put, int(get())))
            put(1)
        except (OSError, ValueError):
            continue
    try:
        yield
    finally:
        for put, n in saved:
            put(n)
