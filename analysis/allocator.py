"""Keep freed memory in the process: numpy's temporaries cost page faults otherwise.

The estimators and the forward model work on batches of (M, n, n) arrays, dozens of
temporaries a call. With glibc's defaults every call grows the heap, frees it, and the
allocator hands the top of the heap back to the kernel (it trims above 128 KB), so the next
call takes a page fault on every 4 KB page of every temporary again: about 1,000 faults per
call at M = 512, which made the ML estimator's forward model and Jacobian 1.8x slower
(docs/performance.md). ``keep_freed_memory`` asks glibc (``mallopt(M_TOP_PAD)``) to keep
TOP_PAD_BYTES of slack at the top of the heap instead; pages that are never touched cost
nothing, so the resident size grows by at most that much.

Called once when ``analysis`` is imported. It does nothing off glibc, or when the user set
MALLOC_TOP_PAD_ (glibc's own variable) in the environment, which then wins.

``release_freed_memory`` is the other half, for a long job between two stages (the fit, then
the evaluation): it hands every free page of the heap back to the kernel (``malloc_trim``),
so that what one stage freed is not counted in the next stage's resident size.
"""

from __future__ import annotations

import ctypes
import functools
import os

TOP_PAD_BYTES = 64 * 2 ** 20
_M_TOP_PAD = -2                    # glibc's mallopt parameter number (malloc.h)
_done = False


@functools.lru_cache(maxsize=1)
def _glibc():
    """The C library of this process when it is glibc, else None."""
    try:
        libc = ctypes.CDLL(None)          # the symbols already loaded: libc among them
    except OSError:
        return None
    return libc if hasattr(libc, "gnu_get_libc_version") else None


def release_freed_memory() -> bool:
    """Return the heap's free pages to the kernel (glibc's malloc_trim); True if it could."""
    libc = _glibc()
    trim = getattr(libc, "malloc_trim", None)
    if trim is None:
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    trim(0)
    return True


def keep_freed_memory(top_pad: int = TOP_PAD_BYTES) -> bool:
    """Set glibc's heap top pad to ``top_pad`` bytes; True if it was set."""
    global _done
    if _done or "MALLOC_TOP_PAD_" in os.environ:
        return False
    mallopt = getattr(_glibc(), "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _done = mallopt(_M_TOP_PAD, int(top_pad)) == 1
    return _done
