"""The flexible curves (``analysis.curves``: curve-angular, curve-amplitude) as float32 firmware
programs: program-memory tables and the PCHIP evaluation the generated C performs.

Each curve's tables hold its knots (rad for an angular curve, cm for an amplitude curve), its
values and its PCHIP knot slopes (``_Curve.knot_slopes``: computed on the host in float64 by
the rule `analysis.curves` evaluates with, then rounded to float32). The C reads them with
``RNB_READ`` (``pgm_read_float`` on the AVR) and performs, per call:

- the interval search: a binary search over the stored knots (lo = the last knot <= u, as
  ``np.searchsorted(..., side="right") - 1``);
- the cubic Hermite of that interval in t = (u - x0) / h in [0, 1]:
  ``y0 + t (m0 + t (c2 + t c3))`` with m = h d, c2 = 3 dy - 2 m0 - m1, c3 = m0 + m1 - 2 dy;
- the out-of-range rules of `analysis.curves`: an angular curve is even and 2 pi periodic
  (|angle|, wrapped into [0, pi] beyond the last knot); an amplitude curve is held at its first
  value closer in than the first knot and falls as y_last (r_last / r)^2 beyond the last.

The amplitude inverse (``inverse_amplitude_model``): NaN at or below 0 and above the first
value, the closed form r_last sqrt(y_last / v) below the last value, otherwise the interval
whose stored values bracket v (binary search over the non-increasing values), then
`NEWTON_STEPS` safeguarded Newton steps on that interval's cubic in t: a bracket [lo, hi] kept
from the sign of each residual, a Newton step accepted only inside it, a bisection otherwise,
from the linear-interpolation start. Fixed steps, no early exit: deterministic, and the numpy
program below takes the same steps element by element.

``evaluate`` / ``forward`` / ``inverse`` (numpy) and ``c_body`` / ``c_forward`` / ``c_inverse``
(C statements) perform the same float32 operations in the same order, so they agree bit for bit.
"""

from __future__ import annotations

import numpy as np

from analysis.errors import InputError
from analysis.estimators.firmware_functions import c_float
from droplet_firmware.range_algorithms import F, f32

#: Safeguarded Newton steps of the amplitude inverse (see the module's docstring).
NEWTON_STEPS = 8
#: The tables' indices are uint8_t.
MAX_KNOTS = 255


class PchipTables:
    """A curve's float32 tables (knots, values, slopes) and the Hermite both programs share."""

    def __init__(self, curve, what: str = "curve"):
        if len(curve.knots) > MAX_KNOTS:
            raise InputError(f"{what}: {len(curve.knots)} knots; the firmware's tables hold at "
                             f"most {MAX_KNOTS}")
        self.xs = f32(curve.x)
        self.ys = f32(curve.y)
        self.ds = f32(curve.knot_slopes)
        self.n = int(self.xs.size)

    def c_tables(self, name: str) -> list[str]:
        out = []
        for suffix, col in (("x", self.xs), ("y", self.ys), ("d", self.ds)):
            body = ", ".join(c_float(v) for v in col)
            out.append(f"static const float {name}_{suffix}[{self.n}] RNB_PROGMEM = {{{body}}};")
        return out

    # -- numpy -------------------------------------------------------------------------------

    def _interval(self, u):
        """The left knot of u's interval (u inside the knots or NaN)."""
        return np.clip(np.searchsorted(self.xs, u, side="right") - 1, 0, self.n - 2)

    def hermite(self, u):
        """The cubic at u (float32 array inside the knots), in the Hermite basis."""
        lo = self._interval(u)
        hi = lo + 1
        x0 = self.xs[lo]
        h = self.xs[hi] - x0
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (u - x0) / h
            s = F(1) - t
            m0 = h * self.ds[lo]
            m1 = h * self.ds[hi]
            a = (F(1) + (t + t)) * self.ys[lo] + t * m0
            b = (F(3) - (t + t)) * self.ys[hi] - s * m1
            return (s * s) * a + (t * t) * b

    # -- C -----------------------------------------------------------------------------------

    def c_search(self, name: str, u: str, column: str, test: str) -> list[str]:
        """A binary search leaving lo, hi = lo + 1 (``test`` true keeps lo = mid)."""
        return [f"uint8_t lo = 0, hi = {self.n - 1};",
                "while (hi - lo > 1) {",
                "\tuint8_t mid = (uint8_t)((lo + hi) >> 1);",
                f"\tif (RNB_READ(&{name}_{column}[mid]) {test} {u}) lo = mid; else hi = mid;",
                "}"]

    def c_hermite(self, name: str, u: str) -> list[str]:
        return (self.c_search(name, u, "x", "<=")
                + [f"float x0 = RNB_READ(&{name}_x[lo]), h = RNB_READ(&{name}_x[hi]) - x0;",
                   f"float t = ({u} - x0) / h, s = 1.0f - t;",
                   f"float m0 = h * RNB_READ(&{name}_d[lo]), m1 = h * RNB_READ(&{name}_d[hi]);",
                   f"float a = (1.0f + (t + t)) * RNB_READ(&{name}_y[lo]) + t * m0;",
                   f"float b = (3.0f - (t + t)) * RNB_READ(&{name}_y[hi]) - s * m1;",
                   "return (s * s) * a + (t * t) * b;"])


class PchipAngularCurve:
    """A curve-angular model: the cubic at |angle|, wrapped into [0, pi] beyond the last knot
    (pi as float32), NaN passing through."""

    def __init__(self, curve, what: str = "angular curve"):
        self.tables = PchipTables(curve, what)
        self.pi = self.tables.xs[-1]                  # the last knot: 180 deg as float32
        self.two_pi = F(2) * self.pi

    def evaluate(self, x):
        u = np.abs(f32(x))
        with np.errstate(invalid="ignore"):
            wrap = u > self.pi
            if wrap.any():
                w = np.abs(np.fmod(u + self.pi, self.two_pi) - self.pi)
                u = np.where(wrap, w, u)
        return np.where(np.isnan(u), u, self.tables.hermite(np.where(np.isnan(u), F(0), u)))

    def c_tables(self, name: str) -> list[str]:
        return self.tables.c_tables(name)

    def c_body(self, x: str, name: str) -> list[str]:
        pi = c_float(self.pi)
        return ([f"float u = fabsf({x});",
                 f"if (u > {pi}) u = fabsf(fmodf(u + {pi}, {c_float(self.two_pi)}) - {pi});",
                 "if (u != u) return u;"]
                + self.tables.c_hermite(name, "u"))


class PchipAmplitudeCurve:
    """A curve-amplitude model A_p(r) and its inverse (see the module's docstring)."""

    def __init__(self, curve, what: str = "amplitude curve", steps: int = NEWTON_STEPS):
        self.tables = t = PchipTables(curve, what)
        self.steps = int(steps)
        self.x0, self.y0, self.xl, self.yl = t.xs[0], t.ys[0], t.xs[-1], t.ys[-1]

    def c_tables(self, name: str) -> list[str]:
        return self.tables.c_tables(name)

    # -- the forward law ---------------------------------------------------------------------

    def forward(self, r):
        r = f32(r)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            inside = (r > self.x0) & (r <= self.xl)
            v = self.tables.hermite(np.where(inside, r, self.x0))
            q = self.xl / r
            v = np.where(r > self.xl, self.yl * (q * q), v)
            v = np.where(r <= self.x0, self.y0, v)
        return np.where(np.isnan(r), r, v)

    def c_forward(self, r: str, name: str) -> list[str]:
        return ([f"if ({r} != {r}) return {r};",
                 f"if ({r} <= {c_float(self.x0)}) return {c_float(self.y0)};",
                 f"if ({r} > {c_float(self.xl)}) {{",
                 f"\tfloat q = {c_float(self.xl)} / {r};",
                 f"\treturn {c_float(self.yl)} * (q * q);",
                 "}"]
                + self.tables.c_hermite(name, r))

    # -- the inverse -------------------------------------------------------------------------

    def inverse(self, lam):
        v = f32(lam)
        t_ = self.tables
        out = np.full(v.shape, F(np.nan), dtype=F)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            far = (v > F(0)) & (v < self.yl)
            out = np.where(far, self.xl * np.sqrt(self.yl / np.where(far, v, F(1))), out)
            out = np.where((v > F(0)) & (v == self.y0) & ~far, self.x0, out)
            inside = (v >= self.yl) & (v < self.y0) & (v > F(0))
            if not inside.any():
                return out
            w = v[inside]
            lo = np.sum(t_.ys[None, :] > w[:, None], axis=1) - 1
            x0 = t_.xs[lo]
            h = t_.xs[lo + 1] - x0
            a0 = t_.ys[lo] - w
            dy = t_.ys[lo + 1] - t_.ys[lo]
            m0 = h * t_.ds[lo]
            m1 = h * t_.ds[lo + 1]
            c2 = (F(3) * dy - F(2) * m0) - m1
            c3 = (m0 + m1) - F(2) * dy
            b2 = c2 + c2
            b3 = F(3) * c3
            t_lo = np.zeros_like(w)
            t_hi = np.ones_like(w)
            t = a0 / (-dy)
            for _ in range(self.steps):
                p = a0 + t * (m0 + t * (c2 + t * c3))
                pos = p > F(0)
                t_lo = np.where(pos, t, t_lo)
                t_hi = np.where(pos, t_hi, t)
                dp = m0 + t * (b2 + t * b3)
                tn = t - p / dp
                ok = (tn >= t_lo) & (tn <= t_hi)
                t = np.where(ok, tn, F(0.5) * (t_lo + t_hi))
            out[inside] = x0 + t * h
        return out

    def c_inverse(self, v: str, name: str) -> list[str]:
        return ([f"if (!({v} > 0.0f)) return NAN;",
                 f"if ({v} < {c_float(self.yl)}) return {c_float(self.xl)} * sqrtf({c_float(self.yl)} / {v});",
                 f"if ({v} > {c_float(self.y0)}) return NAN;",
                 f"if ({v} == {c_float(self.y0)}) return {c_float(self.x0)};"]
                + self.tables.c_search(name, v, "y", ">")
                + [f"float x0 = RNB_READ(&{name}_x[lo]), h = RNB_READ(&{name}_x[hi]) - x0;",
                   f"float a0 = RNB_READ(&{name}_y[lo]) - {v};",
                   f"float dy = RNB_READ(&{name}_y[hi]) - RNB_READ(&{name}_y[lo]);",
                   f"float m0 = h * RNB_READ(&{name}_d[lo]), m1 = h * RNB_READ(&{name}_d[hi]);",
                   "float c2 = (3.0f * dy - 2.0f * m0) - m1;",
                   "float c3 = (m0 + m1) - 2.0f * dy;",
                   "float b2 = c2 + c2, b3 = 3.0f * c3;",
                   "float t_lo = 0.0f, t_hi = 1.0f;",
                   "float t = a0 / (-dy);",
                   f"for (uint8_t k = 0; k < {self.steps}; k++) {{",
                   "\tfloat p = a0 + t * (m0 + t * (c2 + t * c3));",
                   "\tif (p > 0.0f) t_lo = t; else t_hi = t;",
                   "\tfloat dp = m0 + t * (b2 + t * b3);",
                   "\tfloat tn = t - p / dp;",
                   "\tt = (tn >= t_lo && tn <= t_hi) ? tn : 0.5f * (t_lo + t_hi);",
                   "}",
                   "return x0 + t * h;"])
