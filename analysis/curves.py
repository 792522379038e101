"""Flexible, shape-constrained models: monotone piecewise-cubic curves through (knot, value) points.

Between the knots each curve is the monotone piecewise-cubic Hermite interpolant (PCHIP:
Fritsch-Carlson slopes, the weighted harmonic mean of the two neighbouring secants, zero
where they differ in sign), so it never leaves the range of its two neighbouring values:
non-negative values give a non-negative curve, decreasing values a decreasing one.

- ``AngularCurve`` (S(alpha), E(beta)): a function of |angle| on knots from 0 to 180 deg,
  its slope held at 0 at both ends, so it is even, flat at 0 and smooth across +-180 deg.
- ``AmplitudeCurve`` (A_p(r)): knots in cm; held at its first value closer in than the first
  knot, and falling as value_last * (r_last / r)^2 beyond the last.

The interpolant is evaluated from per-interval polynomial coefficients (``np.searchsorted``
over the knots), and ``value_band`` gives d f(x) / d value_k at the four knots each x moves
with, from the Hermite basis and the slopes' own derivatives (K x K): one pass over x, whatever
K (``value_jacobian``: the same as an (N, K) array).
PCHIP is invariant under a rescaling of its abscissa, so knots in degrees or radians give
the same curve. Angles in rad (knots stored in degrees), distances in cm, values in the
factor's units (S, E dimensionless; A in counts).
"""

from __future__ import annotations

from functools import cached_property
from typing import ClassVar

import numpy as np

from analysis.errors import InputError

MIN_KNOTS = 4


def band_dense(c: np.ndarray, V: np.ndarray, K: int) -> np.ndarray:
    """The (N, K) matrix of a band (a curve's ``value_band``): row n holds V[n] at columns c[n]
    (a column met twice in a row holds the sum)."""
    B = np.zeros((c.shape[0], K))
    rows = np.arange(c.shape[0])
    for k in range(c.shape[1]):
        B[rows, c[:, k]] += V[:, k]
    return B


def pchip_slopes(x: np.ndarray, y: np.ndarray, flat_ends: bool) -> np.ndarray:
    """PCHIP's knot slopes (scipy's rule) for values y (..., K) at knots x (K,): the weighted
    harmonic mean of the secants inside, zero at a local extremum; at the ends the one-sided
    three-point estimate limited to keep the curve monotone, or 0 when ``flat_ends``."""
    y = np.asarray(y, dtype=float)
    h = np.diff(x)
    s = np.diff(y, axis=-1) / h
    d = np.zeros_like(y)
    if y.shape[-1] > 2:
        w1 = 2.0 * h[1:] + h[:-1]           # weighs the left secant
        w2 = h[1:] + 2.0 * h[:-1]           # weighs the right one
        left, right = s[..., :-1], s[..., 1:]
        same = (left * right) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            hm = (w1 + w2) / (w1 / np.where(same, left, 1.0) + w2 / np.where(same, right, 1.0))
        d[..., 1:-1] = np.where(same, hm, 0.0)
        if not flat_ends:
            d[..., 0] = _edge(h[0], h[1], s[..., 0], s[..., 1])
            d[..., -1] = _edge(h[-1], h[-2], s[..., -1], s[..., -2])
    elif not flat_ends:
        d[..., 0] = d[..., -1] = s[..., 0]
    return d


def _edge(h0, h1, m0, m1):
    d = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    d = np.where(np.sign(d) != np.sign(m0), 0.0, d)
    return np.where((np.sign(m0) != np.sign(m1)) & (np.abs(d) > np.abs(3.0 * m0)), 3.0 * m0, d)


def _check_table(knots, values, what: str, *, angular: bool):
    k = np.asarray(knots, dtype=float)
    v = np.asarray(values, dtype=float)
    name = "knots_deg" if angular else "knots_cm"
    if k.ndim != 1 or v.shape != k.shape:
        raise InputError(f"{what}: {name} and values must be lists of the same length")
    if k.size < MIN_KNOTS:
        raise InputError(f"{what}: {name} needs at least {MIN_KNOTS} points, got {k.size}")
    if not (np.all(np.isfinite(k)) and np.all(np.isfinite(v))):
        raise InputError(f"{what}: {name} and values must be finite numbers")
    if not np.all(np.diff(k) > 0):
        raise InputError(f"{what}: {name} must be strictly increasing")
    if np.any(v < 0):
        raise InputError(f"{what}: values must be >= 0")
    if angular and (k[0] != 0.0 or k[-1] != 180.0):
        raise InputError(f"{what}: knots_deg must start at 0 and end at 180")
    if not angular and k[0] <= 0:
        raise InputError(f"{what}: knots_cm must be > 0")
    return k, v


class _Curve:
    """The piecewise cubic shared by both kinds: knots ``x`` (in the curve's internal unit)
    and ``values``; ``_poly`` holds, per interval, the value, slope and the t^2, t^3
    coefficients in t = x - x_m."""

    kind: ClassVar[str]
    family: ClassVar[str]
    positive: ClassVar[tuple[str, ...]] = ()
    flat_ends: ClassVar[bool]

    def __init__(self, knots, values, *, where: str = "curve"):
        k, v = _check_table(knots, values, where, angular=self.kind == "angular")
        object.__setattr__(self, "knots", tuple(float(a) for a in k))
        object.__setattr__(self, "values", tuple(float(a) for a in v))

    def __setattr__(self, name, value):
        raise AttributeError(f"{type(self).__name__} is immutable")

    def __eq__(self, other):
        return type(self) is type(other) and self.knots == other.knots and self.values == other.values

    def __hash__(self):
        return hash((type(self), self.knots, self.values))

    def __repr__(self):
        return f"{type(self).__name__}(knots={list(self.knots)}, values={list(self.values)})"

    # -- the internal abscissa ------------------------------------------------------------

    @cached_property
    def x(self) -> np.ndarray:
        return np.asarray(self.knots, dtype=float)

    @cached_property
    def y(self) -> np.ndarray:
        return np.asarray(self.values, dtype=float)

    @cached_property
    def knot_slopes(self) -> np.ndarray:
        """The PCHIP slope at each knot (float64, per unit of ``x``: per rad for the angular
        kind, per cm for the amplitude kind), as the curve evaluates it."""
        return self._slopes(self.y)

    @cached_property
    def _pieces(self):
        """(knots, values, slopes) of the piecewise cubic as evaluated (the angular kind's
        mirrored onto [-180, 0] deg, so that no |a| or sign is taken per call)."""
        return self.x, self.y, self._slopes(self.y)

    @cached_property
    def _poly(self):
        """(K-1, 5): per interval its left knot, the value, slope, t^2 and t^3 coefficients."""
        x, y, d = self._pieces
        h = np.diff(x)
        s = np.diff(y) / h
        c2 = (3.0 * s - 2.0 * d[:-1] - d[1:]) / h
        c3 = (d[:-1] + d[1:] - 2.0 * s) / (h * h)
        return np.ascontiguousarray(np.stack([x[:-1], y[:-1], d[:-1], c2, c3], axis=1))

    def _cubic(self, u):
        """The cubic and its slope at abscissae u inside the evaluated knots (``_pieces``),
        each in its own interval (``_bins``)."""
        if np.ndim(u) == 0:                     # a scalar: numpy's 0-d results are not arrays
            v, s = self._cubic(np.reshape(u, 1))
            return v[0], s[0]
        grid, first, nxt = self._bins
        x0 = self._pieces[0][0]
        s = np.multiply(u, self._inv_width)
        s -= x0 * self._inv_width              # in bins from the first knot
        b = s.astype(np.intp)
        if nxt is None:     # every bin inside one interval, its cubic in tau = s - b in [0, 1)
            tau = np.subtract(s, b, out=s)
            a0, a1, a2, a3 = (np.take(c, b, mode="clip") for c in grid)
            scale = self._inv_width
        else:               # a knot inside a bin: one step past it, then the interval's cubic
            m = np.take(first, b, mode="clip") + (u >= np.take(nxt, b, mode="clip"))
            xm, a0, a1, a2, a3 = (np.take(c, m, mode="clip") for c in self._columns)
            tau = np.subtract(u, xm, out=xm)
            scale = 1.0
        t3 = tau * a3
        a2 += t3                                # a2 + tau a3: Horner's inner term
        slope = np.add(a2, a2, out=a3)          # d/dtau = a1 + tau (2 (a2 + tau a3) + tau a3)
        slope += t3
        slope *= tau
        slope += a1
        if scale != 1.0:
            slope *= scale
        a2 *= tau
        a2 += a1
        a2 *= tau
        a2 += a0
        return a2, slope

    @cached_property
    def _inv_width(self) -> float:
        return 1.0 / float(np.min(np.diff(self._pieces[0])))

    @cached_property
    def _columns(self):
        """The coefficient table's columns (left knot, value, slope, t^2, t^3), contiguous."""
        return tuple(np.ascontiguousarray(self._poly[:, k]) for k in range(5))

    @cached_property
    def _bins(self):
        """The interval lookup without a search: bins as wide as the closest two knots, so at
        most one knot falls inside a bin. When every knot sits on a bin edge (knots on a common
        grid, as the fit places them), each bin carries its interval's cubic re-expanded in
        tau = (x - edge) / width (``grid``: four columns; ``first``, ``nxt`` None); otherwise
        each bin knows its first interval and the knot after which the next begins."""
        x = self._pieces[0]
        w = 1.0 / self._inv_width
        nb = int(np.floor((x[-1] - x[0]) / w + 1e-9)) + 1
        edges = x[0] + w * np.arange(nb)
        steps = (x - x[0]) / w
        if np.all(np.abs(steps - np.rint(steps)) < 1e-9):     # on the grid
            m = np.clip(np.searchsorted(x[1:-1], edges + 0.5 * w, side="right"), 0, x.size - 2)
            xm, a0, a1, a2, a3 = (c[m] for c in self._columns)
            d = edges - xm                      # each bin's start in its interval's t
            b0 = a0 + d * (a1 + d * (a2 + d * a3))
            b1 = a1 + d * (2.0 * a2 + 3.0 * d * a3)
            b2 = a2 + 3.0 * d * a3
            grid = tuple(np.ascontiguousarray(v) for v in (b0, b1 * w, b2 * w * w, a3 * w ** 3))
            return grid, None, None
        first = np.clip(np.searchsorted(x[1:-1], edges, side="right"), 0, x.size - 2)
        nxt = np.append(x[1:-1], np.inf)[first]
        return None, first, nxt

    def _slopes(self, y):
        return pchip_slopes(self.x, y, self.flat_ends)

    @cached_property
    def _slope_jacobian(self) -> np.ndarray:
        """d slope_k / d value_l (K x K) of the knot slopes: a central difference of the slope
        rule over all K values at once (2K small rows), exact for its rational pieces to ~1e-8."""
        y = self.y
        K = y.size
        step = 1e-6 * np.maximum(1.0, np.abs(y))
        Y = np.concatenate([y + np.diag(step), y - np.diag(step)])          # (2K, K)
        D = self._slopes(Y)
        return ((D[:K] - D[K:]) / (2.0 * step[:, None])).T

    @cached_property
    def _band_tables(self):
        """Per interval m (K - 1 rows): the knots m - 1 .. m + 2 (clipped to the ends) and the
        rows m and m + 1 of the slopes' Jacobian at them (0 where a knot is off an end).

        A knot's slope moves with its own value and its neighbours' only (pchip's rule, its
        one-sided ends two knots in), so a point between knots m and m + 1 moves with the values
        m - 1 .. m + 2 alone, whatever K."""
        D = self._slope_jacobian
        K = D.shape[0]
        m = np.arange(K - 1)[:, None]
        band = m + np.arange(-1, 3)[None, :]
        inside = (band >= 0) & (band < K)
        c = np.clip(band, 0, K - 1)
        return c, np.where(inside, D[m, c], 0.0), np.where(inside, D[m + 1, c], 0.0)

    def _band(self, u):
        """(c, V), each (N, 4): the knots c a point at internal abscissa u (clipped to the knots)
        moves with (``_band_tables``), and d f / d value there (0 where c was clipped)."""
        x = self.x
        m = np.clip(np.searchsorted(x, u, side="right") - 1, 0, x.size - 2)
        t = u - x[m]
        h = np.diff(x)[m]
        tt = t / h
        h00 = (1.0 + 2.0 * tt) * (1.0 - tt) ** 2
        h10 = tt * (1.0 - tt) ** 2 * h
        h01 = tt * tt * (3.0 - 2.0 * tt)
        h11 = tt * tt * (tt - 1.0) * h
        c, left, right = self._band_tables      # (take: a row gather, far faster than [m])
        V = h10[:, None] * left.take(m, axis=0)         # the Hermite slopes' part, then the values'
        V += h11[:, None] * right.take(m, axis=0)
        V[:, 1] += h00
        V[:, 2] += h01
        return c.take(m, axis=0), V

    def value_jacobian(self, x) -> np.ndarray:
        """d f(x) / d value_k, shape (N, K), for real x of shape (N,) (``value_band``, dense)."""
        return band_dense(*self.value_band(x), self.x.size)

    # -- the Model interface --------------------------------------------------------------

    @property
    def params(self) -> dict[str, float]:
        """The values by knot (``v0`` .. ``v{K-1}``)."""
        return {f"v{k}": v for k, v in enumerate(self.values)}

    def param_unit(self, name: str) -> str:
        """The unit of a knot value: counts for an amplitude curve, else dimensionless ("1")."""
        return "counts" if self.kind == "amplitude" else "1"

    def to_dict(self) -> dict:
        return {"family": self.family, self._knot_key: list(self.knots), "values": list(self.values)}


class AngularCurve(_Curve):
    """S(alpha) or E(beta) = the monotone cubic through (|angle| knot, value), flat at 0 and
    180 deg (even, smooth through the back). ``knots`` in degrees, from 0 to 180."""

    kind: ClassVar[str] = "angular"
    family: ClassVar[str] = "curve-angular"
    flat_ends: ClassVar[bool] = True
    _knot_key: ClassVar[str] = "knots_deg"

    @cached_property
    def x(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.knots, dtype=float))

    @cached_property
    def _pieces(self):
        """The curve mirrored onto [-pi, 0]: f(-a) = f(a), f'(-a) = -f'(a) (f'(0) = 0)."""
        x, y, d = self.x, self.y, self._slopes(self.y)
        return (np.concatenate([-x[:0:-1], x]), np.concatenate([y[:0:-1], y]),
                np.concatenate([-d[:0:-1], d]))

    def _fold(self, a):
        """|a| folded into [0, pi] (a real, rad)."""
        u = np.abs(np.mod(np.asarray(a, dtype=float) + np.pi, 2.0 * np.pi) - np.pi)
        return np.minimum(u, np.pi)

    def __call__(self, a):
        a = np.asarray(a)
        if np.iscomplexobj(a):          # a complex step: f(a + ih) = f(a) + i h f'(a)
            v, s = self.value_and_slope(np.real(a))
            return v + 1j * np.imag(a) * s
        return self.value_and_slope(a)[0]

    def value_and_slope(self, a):
        """f(a) and f'(a) (a real, rad): the cubic at |a|, the slope signed like a."""
        a = np.asarray(a, dtype=float)
        if a.size and not (a.min() >= -np.pi and a.max() <= np.pi):   # wrap first (NaN stays)
            a = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
        return self._cubic(a)

    def value_band(self, a):
        """d f(a) / d value_k as a band (``_band``: knots c and slopes V, each (N, 4)), for real a
        (rad) of shape (N,)."""
        return self._band(self._fold(np.asarray(a, dtype=float).reshape(-1)))


class AmplitudeCurve(_Curve):
    """A_p(r) = the monotone cubic through (r knot, counts) inside the knots; held at the first
    value closer in, value_last * (r_last / r)^2 beyond the last. ``knots`` in cm."""

    kind: ClassVar[str] = "amplitude"
    family: ClassVar[str] = "curve-amplitude"
    flat_ends: ClassVar[bool] = False
    _knot_key: ClassVar[str] = "knots_cm"

    def _slopes(self, y):
        """PCHIP's slopes, the last one the tail's -2 y_last / r_last (so A is smooth through
        the last knot), limited to 3 times the last secant (so the last interval stays
        monotone) and 0 where that secant is not falling."""
        d = pchip_slopes(self.x, y, False)
        last, before = y[..., -1], y[..., -2]
        secant = (last - before) / (self.x[-1] - self.x[-2])
        d[..., -1] = np.where(secant < 0, np.maximum(-2.0 * last / self.x[-1], 3.0 * secant), 0.0)
        return d

    def __call__(self, r):
        r = np.asarray(r)
        if np.iscomplexobj(r):
            v, s = self.value_and_slope(np.real(r))
            return v + 1j * np.imag(r) * s
        return self.value_and_slope(r)[0]

    def value_and_slope(self, r):
        """A(r) and A'(r) (r real, cm)."""
        r = np.asarray(r, dtype=float)
        x = self.x
        lo, hi = (float(r.min()), float(r.max())) if r.size else (x[0], x[0])
        u = r if lo >= x[0] and hi <= x[-1] else np.clip(r, x[0], x[-1])
        v, s = self._cubic(u)
        if lo < x[0]:
            s = np.where(r < x[0], 0.0, s)
        if hi > x[-1] or not np.isfinite(hi):
            beyond = r > x[-1]
            with np.errstate(divide="ignore", invalid="ignore"):
                q = (x[-1] / np.where(beyond, r, x[-1])) ** 2
            v = np.where(beyond, self.y[-1] * q, v)
            s = np.where(beyond, -2.0 * self.y[-1] * q / np.where(beyond, r, 1.0), s)
        return v, s

    def value_band(self, r):
        """d A(r) / d value_k as a band (``_band``: knots c and slopes V, each (N, 4)), for real r
        (cm) of shape (N,); beyond the last knot, (r_last / r)^2 on the last value alone."""
        r = np.asarray(r, dtype=float).reshape(-1)
        x = self.x
        c, V = self._band(np.clip(r, x[0], x[-1]))
        beyond = r > x[-1]
        if beyond.any():
            V[beyond] = 0.0
            V[beyond, 2] = (x[-1] / r[beyond]) ** 2     # the band's third knot: the last one
        return c, V

    def inverse(self, lam):
        """r (cm) for intensity lam: the decreasing curve inverted (bisection on the cubic
        inside the knots, closed form beyond the last); NaN where no distance gives lam (above
        the first value, at or below 0, or where the curve is flat)."""
        lam = np.asarray(lam, dtype=float)
        x, y = self.x, self.y
        out = np.full(lam.shape, np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            far = (lam > 0) & (lam < y[-1])
            out = np.where(far, x[-1] * np.sqrt(y[-1] / np.where(far, lam, 1.0)), out)
        inside = (lam >= y[-1]) & (lam <= y[0]) & np.isfinite(lam)
        if inside.any():
            target = lam[inside]
            lo = np.full(target.shape, x[0])
            hi = np.full(target.shape, x[-1])
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                above = self.value_and_slope(mid)[0] > target
                lo = np.where(above, mid, lo)
                hi = np.where(above, hi, mid)
            out[inside] = 0.5 * (lo + hi)
        return out


CURVES: dict[str, type[_Curve]] = {c.family: c for c in (AngularCurve, AmplitudeCurve)}


def is_curve(model) -> bool:
    return isinstance(model, _Curve)


def curve_from_dict(d: dict, where: str, kind: str | None = None) -> _Curve:
    """A curve from ``{"family": "curve-angular", "knots_deg": [...], "values": [...]}`` or
    ``{"family": "curve-amplitude", "knots_cm": [...], "values": [...]}``."""
    cls = CURVES[d["family"]]
    key = cls._knot_key
    unknown = set(d) - {"family", key, "values"}
    if unknown:
        raise InputError(f"{where}: unknown key(s) {sorted(unknown)} for {cls.family}")
    knots, values = d.get(key), d.get("values")
    for name, v in ((key, knots), ("values", values)):
        if not isinstance(v, list) or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                              for a in v):
            raise InputError(f"{where}: {name} must be a list of numbers")
    return cls(knots, values, where=where)


def angular_curve_of(model, knots_deg) -> AngularCurve:
    """The angular curve through ``model`` (any S or E, rad) at ``knots_deg`` (0 to 180)."""
    k = np.asarray(knots_deg, dtype=float)
    v = np.maximum(np.real(np.asarray(model(np.deg2rad(k)), dtype=complex)), 0.0)
    return AngularCurve(k, np.where(np.isfinite(v), v, 0.0))


def amplitude_curve_of(model, knots_cm) -> AmplitudeCurve:
    """The amplitude curve through ``model`` (any A, cm) at ``knots_cm``, made non-increasing
    and non-negative (a family with a pole gives its value just outside the pole inside it)."""
    k = np.asarray(knots_cm, dtype=float)
    v = np.real(np.asarray(model(k), dtype=complex))
    finite = np.isfinite(v)
    top = float(np.max(v[finite])) if finite.any() else 0.0
    v = np.where(finite, v, top)
    v = np.minimum.accumulate(np.maximum(v, 0.0))
    return AmplitudeCurve(k, v)
