"""The benchmark sections: each measures its figures and adds them to the Results."""

from __future__ import annotations

import numpy as np

from benchmarks.common import Results, best_time


def _poses(rng, N, rmin=6.0, rmax=30.0):
    return rng.uniform(rmin, rmax, N), rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)


def paper_estimator(res: Results, quick: bool = False) -> None:
    """The paper's estimator: vectorised batches 1e3..1e6 against a per-matrix Python loop."""
    from analysis.estimators import paper
    from analysis.forward import brightness
    from analysis.models import ModelSet

    m = ModelSet.published()
    rng = np.random.default_rng(1)
    sizes = [10 ** 3, 10 ** 4, 10 ** 5] + ([] if quick else [10 ** 6])
    L_all = brightness(m, *_poses(rng, sizes[-1]))
    rates = {}
    for N in sizes:
        L = L_all[:N]
        t = best_time(lambda: paper.estimate(L, m), repeat=3)
        rates[N] = N / t
        res.add(f"paper estimator, batch {N:.0e}", N / t, "matrices/s",
                ">= 1e6" if N == sizes[-1] else "", (N / t >= 1e6) if N == sizes[-1] else None)
    n_loop = 300 if quick else 2000
    t_loop = best_time(lambda: [paper.estimate(L_all[k], m) for k in range(n_loop)], repeat=1)
    loop_rate = n_loop / t_loop
    res.add("paper estimator, per-matrix Python loop", loop_rate, "matrices/s")
    ratio = rates[sizes[-1]] / loop_rate
    res.add("paper estimator, vectorised / loop", ratio, "x", ">= 20", ratio >= 20)
    # scaling: time per matrix across batch sizes (linear cost = flat per-matrix time)
    per = [1e9 / rates[N] for N in sizes]
    res.add("paper estimator, ns/matrix at 1e3 vs largest", per[0] / per[-1], "ratio",
            note="> 1: fixed per-call overhead dominates small batches")


def forward_model(res: Results, quick: bool = False) -> None:
    """The forward model (eqs. 1-4): brightness matrices a second."""
    from analysis.forward import brightness
    from analysis.models import ModelSet

    m = ModelSet.published()
    rng = np.random.default_rng(2)
    N = 10 ** 5 if quick else 10 ** 6
    R, th, ph = _poses(rng, N)
    t = best_time(lambda: brightness(m, R, th, ph), repeat=3)
    res.add(f"forward model, batch {N:.0e}", N / t, "matrices/s")


SECTIONS = {
    "paper": paper_estimator,
    "forward": forward_model,
}
