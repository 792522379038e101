"""The joint model of all entries:
lambda_ij = g_i h_j S(alpha_ij - o_i) E(beta_ij - e_j) A_p(r_ij).

One parameter vector holds the free coefficients of S, E and each A_p, then
(when the units are fitted) the log sensor gains, log emitter gains, sensor
offsets o_i and emitter offsets e_j (rad; emitter j points at psi_j + e_j). Gauge:
the gains' geometric means are 1 (the last log gain is minus the sum of the
others); the offsets' mean is 0 when ``offset_gauge`` is "mean-zero" (the last
offset is minus the sum), or all n offsets are free when it is "free" (S and E are
even, so a common offset is seen in the data against the gantry's known angles). The Jacobian is
analytic for the units and a one-sided difference of each factor alone for its
coefficients, so it costs a few factor evaluations, not a full model per column.

Entries that share their geometry (``Samples.groups``: a point's repeats) share their factors,
so predictions and the Jacobian are computed a group at a time: ``grouped_jacobian`` gives the
rows of one entry of each group, which the lean solver takes whole (``fitting.Grouped``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.platform import wrap_angle
from calibration.families import Component
from calibration.samples import Samples

OFFSET_GAUGES = ("mean-zero", "free")
OFFSET_BOUND_RAD = 0.5


@dataclass
class Units:
    """Per-unit calibration: sensor gains g_i, emitter gains h_j, sensor offsets o_i and
    emitter offsets e_j (rad)."""

    sensor_gain: np.ndarray
    emitter_gain: np.ndarray
    sensor_offset_rad: np.ndarray
    emitter_offset_rad: np.ndarray

    @classmethod
    def identity(cls, n: int) -> "Units":
        return cls(np.ones(n), np.ones(n), np.zeros(n), np.zeros(n))


class JointModel:
    """Predictions and Jacobian of eq. 4 with per-unit factors over a set of samples."""

    def __init__(self, samples: Samples, sensor: Component, emitter: Component,
                 amplitudes: dict[int, Component], fit_units: bool = True,
                 fixed_units: Units | None = None, offset_gauge: str = "free"):
        if offset_gauge not in OFFSET_GAUGES:
            raise ValueError(f"offset_gauge must be one of {OFFSET_GAUGES}")
        self.samples = samples
        self.n = samples.platform.n
        self.sensor, self.emitter = sensor, emitter
        self.amplitudes = {int(p): c for p, c in sorted(amplitudes.items())}
        self.fit_units = fit_units
        self.fixed_units = fixed_units or Units.identity(self.n)
        self.offset_gauge = offset_gauge
        self._layout()
        # the factors at the last parameter vector on the fitted samples: a solver asks for the
        # residuals and then the Jacobian at one point, and both start from these
        self._last: tuple[bytes, tuple] | None = None
        self._powers_checked = False

    # -- parameter layout ---------------------------------------------------------------

    def _layout(self):
        self.slices, names, start, lo, hi = {}, [], [], [], []
        k = 0

        def add(key, comp_names, comp_start, comp_bounds):
            nonlocal k
            self.slices[key] = slice(k, k + len(comp_names))
            k += len(comp_names)
            names.extend(comp_names)
            start.extend(comp_start)
            lo.extend(b[0] for b in comp_bounds)
            hi.extend(b[1] for b in comp_bounds)

        add("sensor", self.sensor.names(), self.sensor.start, self.sensor.bounds)
        add("emitter", self.emitter.names(), self.emitter.start, self.emitter.bounds)
        for p, c in self.amplitudes.items():
            add(f"amplitude.{p}", c.names(), c.start, c.bounds)
        if self.fit_units:
            m = self.n - 1
            inf = (-np.inf, np.inf)
            add("log_g", [f"units.log_sensor_gain.{i}" for i in range(m)], [0.0] * m, [inf] * m)
            add("log_h", [f"units.log_emitter_gain.{j}" for j in range(m)], [0.0] * m, [inf] * m)
            no = m if self.offset_gauge == "mean-zero" else self.n
            add("offset", [f"units.sensor_offset_rad.{i}" for i in range(no)], [0.0] * no,
                [(-OFFSET_BOUND_RAD, OFFSET_BOUND_RAD)] * no)
            add("e_offset", [f"units.emitter_offset_rad.{j}" for j in range(no)], [0.0] * no,
                [(-OFFSET_BOUND_RAD, OFFSET_BOUND_RAD)] * no)
        self.names = names
        self.x0 = np.asarray(start, dtype=float)
        self.lower = np.asarray(lo, dtype=float)
        self.upper = np.asarray(hi, dtype=float)
        # start strictly inside the bounds
        span = np.where(np.isfinite(self.upper - self.lower), self.upper - self.lower, 2.0)
        self.x0 = np.clip(self.x0, self.lower + 1e-6 * span, self.upper - 1e-6 * span)

    def _gauge(self, free: np.ndarray) -> np.ndarray:
        return np.concatenate([free, [-free.sum()]])

    def units(self, theta) -> Units:
        """The per-unit factors at parameter vector ``theta``."""
        if not self.fit_units:
            return self.fixed_units
        th = np.asarray(theta, dtype=float)
        off, eoff = th[self.slices["offset"]], th[self.slices["e_offset"]]
        mean_zero = self.offset_gauge == "mean-zero"
        return Units(np.exp(self._gauge(th[self.slices["log_g"]])),
                     np.exp(self._gauge(th[self.slices["log_h"]])),
                     self._gauge(off) if mean_zero else off.copy(),
                     self._gauge(eoff) if mean_zero else eoff.copy())

    def models(self, theta, tolerant: bool = True):
        """(S, E, {power: A_p}) at ``theta``; ``tolerant=False`` builds the plain model classes."""
        th = np.asarray(theta, dtype=float)
        S = self.sensor.build(th[self.slices["sensor"]], tolerant)
        E = self.emitter.build(th[self.slices["emitter"]], tolerant)
        A = {p: c.build(th[self.slices[f"amplitude.{p}"]], tolerant) for p, c in self.amplitudes.items()}
        return S, E, A

    # -- evaluation --------------------------------------------------------------------

    def _factors(self, theta, s: Samples):
        """(S, E, A, alpha, beta, g h, S(alpha), E(beta), A(r)) of every entry of ``s`` at
        ``theta`` (read-only)."""
        if s is not self.samples:
            return self._factors_of(theta, s)
        S, E, A, *per = self._own_factors(theta)
        if self.groups is None:
            return (S, E, A, *per)
        inv = self.groups[1]
        return (S, E, A, *(x[inv] for x in per))

    def _own_factors(self, theta):
        """``_factors`` of the fitted samples, one entry of each group when they are grouped
        (``groups``); kept for the next call (a solver asks for the residuals and then the
        Jacobian at one point)."""
        key = np.asarray(theta, dtype=float).tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        s = self.samples if self.groups is None else self.samples.grouped
        out = self._factors_of(theta, s)
        self._last = (key, out)
        return out

    def _factors_of(self, theta, s: Samples):
        S, E, A = self.models(theta)
        u = self.units(theta)
        alpha = wrap_angle(s.alpha0 - u.sensor_offset_rad[s.i])
        beta = wrap_angle(s.beta - u.emitter_offset_rad[s.j])
        gh = u.sensor_gain[s.i] * u.emitter_gain[s.j]
        sv = np.real(S(alpha))
        ev = np.real(E(beta))
        av = np.empty(s.y.shape)
        for p, model in A.items():
            sel = s.power == p
            av[sel] = np.real(model(s.r[sel]))
        return S, E, A, alpha, beta, gh, sv, ev, av

    def predict(self, theta, samples: Samples | None = None) -> np.ndarray:
        """lambda (counts) of every entry of ``samples`` (default: the fitted ones)."""
        s = samples if samples is not None else self.samples
        if s is not self.samples or not self._powers_checked:
            missing = set(np.unique(s.power).tolist()) - set(self.amplitudes)
            if missing:
                raise ValueError(f"no amplitude component for power(s) {sorted(missing)}")
            self._powers_checked |= s is self.samples
        if s is self.samples:
            lam = self.group_predict(theta)
        else:
            *_, gh, sv, ev, av = self._factors_of(theta, s if s.groups is None else s.grouped)
            lam = gh * sv * ev * av
        return lam if s.groups is None else lam[s.groups[1]]

    def group_predict(self, theta) -> np.ndarray:
        """lambda at one entry of each group of the fitted samples (``groups``; every entry's
        when they are not grouped): what ``grouped_jacobian``'s rows are of."""
        *_, gh, sv, ev, av = self._own_factors(theta)
        return gh * sv * ev * av

    @property
    def groups(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The fitted samples' groups (``Samples.groups``): entries of one group share their
        factors, so their prediction and their row of the Jacobian."""
        return self.samples.groups

    def grouped_jacobian(self, theta, pad: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
        """(G, inv): d lambda / d theta at one entry of each group (``groups``), (U + pad, P),
        and the group of every entry (row e of ``jacobian`` is G[inv[e]]); (``jacobian``, None)
        when the entries are not grouped. ``pad`` as for ``jacobian``."""
        if self.groups is None:
            return self.jacobian(theta, pad), None
        th = np.asarray(theta, dtype=float)
        G = self._jacobian_at(th, self.samples.grouped, self._own_factors(th), pad)
        return G, self.groups[1]

    def jacobian(self, theta, pad: int = 0) -> np.ndarray:
        """d lambda / d theta, shape (N, P); ``pad`` rows more below, left for the caller to
        fill (a prior's pseudo-entries), so that the largest array of a fit is made once."""
        th = np.asarray(theta, dtype=float)
        return self._jacobian_at(th, self.samples, self._factors(th, self.samples), pad)

    def _jacobian_at(self, th, s: Samples, factors, pad: int) -> np.ndarray:
        """``jacobian``'s rows for the entries ``s`` at their ``factors`` (``_factors``)."""
        S, E, A, alpha, beta, gh, sv, ev, av = factors
        lam = gh * sv * ev * av
        N = s.y.size
        J = np.empty((N + pad, th.size), order="F")
        Jn = J[:N]

        def fill(comp, key, x, base, weight, sel=None):
            """The columns of component ``comp`` (its factor ``base`` at ``x``), times the
            other factors ``weight``, into J (rows ``sel`` only, the others 0)."""
            sl = self.slices[key]
            vals = th[sl]
            xs = x if sel is None else x[sel]
            if hasattr(comp, "jacobian_into"):       # a flexible curve: straight from its band
                comp.jacobian_into(vals, xs, weight if sel is None else weight[sel], Jn[:, sl],
                                   None if sel is None else np.flatnonzero(sel))
                return
            block = np.empty((xs.size, vals.size))
            for k in range(vals.size):
                h = 1e-6 * max(1.0, abs(vals[k]))
                v = vals.copy()
                v[k] += h
                block[:, k] = (np.real(comp.build(v)(xs)) - base) / h
            if sel is None:
                np.multiply(block, weight[:, None], out=Jn[:, sl])
            else:
                Jn[:, sl] = 0.0
                Jn[sel, sl] = block * weight[sel][:, None]

        fill(self.sensor, "sensor", alpha, sv, gh * ev * av)
        fill(self.emitter, "emitter", beta, ev, gh * sv * av)
        gsv = gh * sv * ev
        for p, comp in self.amplitudes.items():
            sel = s.power == p
            fill(comp, f"amplitude.{p}", s.r, av[sel], gsv, sel)
        if self.fit_units:
            m = self.n - 1
            last_i = s.i == m
            last_j = s.j == m

            def gauged(key, d, unit, last):
                """The columns of a parameter set whose last member is minus the others' sum:
                d at unit k's entries, -d at the last unit's, 0 elsewhere."""
                start = self.slices[key].start
                signed = np.where(last, -d, d)
                for k in range(m):
                    Jn[:, start + k] = signed * ((unit == k) | last)

            # d lambda / d log g_k (log h_k): lambda itself, gauged (the gains' product is 1)
            gauged("log_g", lam, s.i, last_i)
            gauged("log_h", lam, s.j, last_j)
            dS, dE = _slope(S, alpha), _slope(E, beta)
            # d lambda / d o_i (d e_j) for the entry's own sensor i (emitter j)
            for key, d_off, unit, last in (("offset", -gh * dS * ev * av, s.i, last_i),
                                           ("e_offset", -gh * sv * dE * av, s.j, last_j)):
                if self.offset_gauge == "mean-zero":
                    gauged(key, d_off, unit, last)
                else:
                    start = self.slices[key].start
                    for k in range(self.n):
                        Jn[:, start + k] = d_off * (unit == k)
        return J


def _slope(model, a):
    """d model / d a at a (rad): a flexible curve's own slope (it is C1), a family's central
    difference (the tolerant fit families are not: their branches may not meet, and the
    difference across the gap is what steers a fit away from it)."""
    if hasattr(model, "value_band"):
        return model.value_and_slope(a)[1]
    h = 1e-5
    return (np.real(model(a + h)) - np.real(model(a - h))) / (2 * h)
