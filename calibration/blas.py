"""To be deleted: ``calibration.calibrate`` still imports ``one_blas_thread`` from here.

The fit's callers (``droplet-rig fit``, reproduce, the benchmarks) limit BLAS to one thread
with ``threadpoolctl.threadpool_limits`` as a context around ``fit_runs``; the library sets
nothing itself. Until ``calibration.calibrate`` drops its call, this is that same context
(threadpoolctl knows OpenBLAS, MKL and BLIS; the /proc/self/maps scan is gone).
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def one_blas_thread() -> threadpool_limits:
    """Within the block, every loaded BLAS uses one thread (threadpoolctl)."""
    return threadpool_limits(limits=1, user_api="blas")
