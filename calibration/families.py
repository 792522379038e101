"""What a fit may vary in each model: family, fixed and free parameters, generic starts, bounds.

A ``Component`` names one factor of eq. 4 (the sensor model S, the emitter
model E, or the amplitude model A_p of one emitter power) and builds the
``analysis.models`` value from a vector of free parameters. During a fit the
paper's piecewise families may pass through coefficients whose branches do not
meet; there the breakpoint is taken where the branches come closest (which is
continuous with the meeting point), so the optimiser sees a continuous function.
Angles in rad, distances in cm, intensities in counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from analysis.curves import AmplitudeCurve, AngularCurve, amplitude_curve_of, angular_curve_of
from analysis.errors import InputError
from analysis.models import (FAMILIES, Cosine, CosinePower, Exponential, InverseSquare, Model,
                             OffsetInverseSquare, PaperEmitter, PaperSensor, SqrtCosine,
                             smallest_positive_root)

#: The paper's normalisation (eqs. 19-20): S(0) = 1 and E(0) = 0.9375; A carries the scale.
SENSOR_AT_ZERO = 1.0
EMITTER_AT_ZERO = 0.9375


def sensor_breakpoint(c0: float, c4: float, k: float) -> float:
    """|a| (rad) where c0 - c4 a^4 meets k / a^4; where they never meet, where they come closest."""
    disc = c0 * c0 - 4.0 * c4 * k
    if disc >= 0 and c0 + np.sqrt(disc) > 0:
        u = 2.0 * k / (c0 + np.sqrt(disc))          # smallest positive root of c4 u^2 - c0 u + k
    else:
        u = np.sqrt(k / c4) if c4 > 0 else 1.0      # minimum of the gap k/u - c0 + c4 u
    return float(max(u, 1e-12) ** 0.25)


def emitter_breakpoint(c0: float, c2: float, c4: float, k: float) -> float:
    """|b| (rad) where c0 + c2 b^2 - c4 b^4 meets k / b^4; where they never meet, closest approach."""
    v = smallest_positive_root([-c4, c2, c0, 0.0, -k])          # in v = b^2
    if v is None:
        v = smallest_positive_root([2.0 * c4, -c2, 0.0, 0.0, -2.0 * k])  # d/dv of the gap = 0
    return float(np.sqrt(v)) if v is not None else 1.0


def branches_meet(component, values) -> bool:
    """Whether the family ``component`` at ``values`` is a model of its family: the paper's S
    and E are two branches that meet at a breakpoint, and a fit (which evaluates them
    tolerantly) can end where they never meet; models.json refuses such a model. Other
    families and the curves always are."""
    if getattr(component, "cls", None) not in (PaperSensor, PaperEmitter):
        return True
    try:
        component.build(values, tolerant=False).breakpoint
    except InputError:
        return False
    return True


class _FitSensor(PaperSensor):
    """PaperSensor whose breakpoint never raises (for use inside a fit only)."""

    @cached_property
    def breakpoint(self) -> float:
        return sensor_breakpoint(self.c0, self.c4, self.k)


class _FitEmitter(PaperEmitter):
    """PaperEmitter whose breakpoint never raises (for use inside a fit only)."""

    @cached_property
    def breakpoint(self) -> float:
        return emitter_breakpoint(self.c0, self.c2, self.c4, self.k)


#: Inside a fit, A(r) = a / (r - r0)^2 + c is held at its value at r0 + POLE_HOLD_CM closer in
#: (as bright as the family gets), so r0 may move past entries while the fit converges.
POLE_HOLD_CM = 0.05


class _FitOffsetInverseSquare(OffsetInverseSquare):
    """OffsetInverseSquare held constant inside r0 + POLE_HOLD_CM (for use inside a fit only;
    its ``value_and_slope`` is the complex step through this ``__call__``)."""

    def __call__(self, r):
        gap = np.maximum(np.real(np.asarray(r)) - self.r0, POLE_HOLD_CM)
        return self.a / (gap * gap) + self.c


_TOLERANT = {PaperSensor: _FitSensor, PaperEmitter: _FitEmitter,
             OffsetInverseSquare: _FitOffsetInverseSquare}


@dataclass(frozen=True)
class Component:
    """One factor of eq. 4: ``role`` ("sensor", "emitter" or "amplitude"), its family, the
    parameters held ``fixed``, the ``free`` ones with their ``start`` values and ``bounds``."""

    role: str
    family: str
    fixed: dict = field(default_factory=dict)
    free: tuple[str, ...] = ()
    start: tuple[float, ...] = ()
    bounds: tuple[tuple[float, float], ...] = ()
    power: int | None = None

    @property
    def cls(self) -> type[Model]:
        return FAMILIES[self.family]

    @property
    def label(self) -> str:
        return self.role if self.power is None else f"amplitude.{self.power}"

    def names(self) -> list[str]:
        """Qualified names of the free parameters, e.g. ``sensor.c4``, ``amplitude.255.a``."""
        return [f"{self.label}.{p}" for p in self.free]

    def build(self, values, tolerant: bool = True) -> Model:
        """The model with the free parameters set to ``values``."""
        params = dict(self.fixed)
        params.update({k: float(v) for k, v in zip(self.free, values)})
        cls = _TOLERANT.get(self.cls, self.cls) if tolerant else self.cls
        return cls(**params)

    def held(self, values, keep_free: tuple[str, ...] = ()) -> "Component":
        """This component with the free parameters set to ``values`` and held, except ``keep_free``."""
        params = dict(self.fixed)
        params.update({k: float(v) for k, v in zip(self.free, values)})
        free = tuple(k for k in self.free if k in keep_free)
        bounds = tuple(b for k, b in zip(self.free, self.bounds) if k in keep_free)
        fixed = {k: v for k, v in params.items() if k not in free}
        return Component(self.role, self.family, fixed, free, tuple(params[k] for k in free), bounds,
                         self.power)

    def with_start(self, values) -> "Component":
        return Component(self.role, self.family, self.fixed, self.free,
                         tuple(float(v) for v in values), self.bounds, self.power)


def sensor_component(family: str = "paper-sensor") -> Component:
    """S(alpha) with S(0) = 1 fixed; generic starts (not the published values)."""
    if family == "paper-sensor":
        return Component("sensor", family, {"c0": SENSOR_AT_ZERO}, ("c4", "k"), (1.0, 0.1),
                         ((-np.inf, np.inf), (1e-6, np.inf)))
    return _angular_stand_in("sensor", family, SENSOR_AT_ZERO)


def emitter_component(family: str = "paper-emitter") -> Component:
    """E(beta) with E(0) = 0.9375 fixed; generic starts."""
    if family == "paper-emitter":
        return Component("emitter", family, {"c0": EMITTER_AT_ZERO}, ("c2", "c4", "k"),
                         (0.0, 1.0, 0.2), ((-np.inf, np.inf), (-np.inf, np.inf), (1e-6, np.inf)))
    return _angular_stand_in("emitter", family, EMITTER_AT_ZERO)


def _angular_stand_in(role: str, family: str, at_zero: float) -> Component:
    if family == Cosine.family or family == SqrtCosine.family:
        return Component(role, family, {"scale": at_zero})
    if family == CosinePower.family:
        return Component(role, family, {"scale": at_zero}, ("m",), (1.0,), ((1e-3, 50.0),))
    raise ValueError(f"{family!r} is not an angular family")


def amplitude_component(power: int, family: str = "offset-inverse-square",
                        r_max_cm: float = 100.0, scale: float = 1000.0,
                        r_typical_cm: float = 10.0) -> Component:
    """A_p(r) with generic starts: ``scale`` (counts at 1 cm, from the data) and no offset."""
    if family == OffsetInverseSquare.family:
        return Component("amplitude", family, {}, ("a", "r0", "c"), (scale, 0.0, 0.0),
                         ((1e-9, np.inf), (-np.inf, r_max_cm), (-np.inf, np.inf)), power)
    if family == InverseSquare.family:
        return Component("amplitude", family, {}, ("a",), (scale,), ((1e-9, np.inf),), power)
    if family == Exponential.family:
        s = r_typical_cm / 2.0
        return Component("amplitude", family, {}, ("a", "s"), (scale / r_typical_cm ** 2 * np.exp(2.0), s),
                         ((1e-9, np.inf), (1e-3, np.inf)), power)
    raise ValueError(f"{family!r} is not an amplitude family")


#: The stand-ins the paper's section IV names, per factor.
SENSOR_STAND_INS = ("cos", "sqrt-cos", "cos-power")
EMITTER_STAND_INS = ("cos", "sqrt-cos", "cos-power")
AMPLITUDE_STAND_INS = ("inverse-square", "exp")


# --- the flexible kind: monotone cubic curves through free knot values ------------------------

#: Where the flexible S and E place their knots (deg): every 7.5 deg to 82.5, every 2.5 deg from
#: 82.5 to 105 and every 15 deg behind, all on one 2.5-deg grid, so evaluation needs no search
#: (analysis.curves). A part's pattern falls fastest where it ends: a bare LED's or
#: phototransistor's cos^m with m < 1 has an infinite slope at the package's edge at 90 deg, and
#: a lens or the shell in front moves that edge by several degrees. (Fine knots from 77.5 deg
#: let the curves wiggle between a coarse sweep's angles: 2.6 % against 1.6 % of the peak on
#: 5.4-deg sweeps of a smooth pattern.)
ANGLE_KNOTS_DEG = tuple(sorted({7.5 * k for k in range(12)} | {82.5 + 2.5 * k for k in range(10)}
                               | {120.0, 135.0, 150.0, 165.0, 180.0}))
#: The value (over the curve's value at 0) above which a pattern still shines at the last knot
#: the fitted entries see, so that the knot past it is free (``curve_component_like``).
EDGE_LIGHT = 0.02
#: A knot's value (an amplitude decrement) is a free parameter only where at least this many
#: fitted entries lie within one knot spacing of its knot; elsewhere it is held at its start,
#: the family fit's (beyond the entries the family's form is the better guess than a straight
#: continuation, and a value no entry sees would wander in the fit without changing its cost).
MIN_KNOT_SUPPORT = 20
#: A_p's last knot: at or below this quantile of the fitted entries' r (the 1/r^2 tail beyond).
AMPLITUDE_LAST_KNOT_QUANTILE = 0.98


def _amplitude_step(x: float) -> float:
    return 0.5 if x < 10 else 1.0 if x < 16 else 2.0 if x < 26 else 3.0


def amplitude_knots(r_lo: float, r_hi: float) -> tuple[float, ...]:
    """Knots (cm) for A_p over entries at r_lo..r_hi: from the 0.5-cm grid point at or below
    r_lo, 0.5 cm apart up to 10 cm, 1 cm to 16 cm, 2 cm to 26 cm, 3 cm beyond (A falls as about
    1/r^2, its curvature with it), to the last knot at or below r_hi (at least 4 knots); all on
    one 0.5-cm grid. Past the last knot the curve is its 1/r^2 tail, so the entries beyond it
    fit the tail's level with the knot's, rather than a knot past the data that few entries see."""
    knots = [max(float(np.floor(2.0 * r_lo) / 2.0), 0.5)]
    while knots[-1] + _amplitude_step(knots[-1]) <= r_hi or len(knots) < 4:
        knots.append(knots[-1] + _amplitude_step(knots[-1]))
    return tuple(knots)


def knot_support(knots, x) -> np.ndarray:
    """Entries x (same unit as knots) within the neighbouring intervals of each knot (K,)."""
    k = np.asarray(knots, dtype=float)
    lo = np.concatenate([[k[0]], k[:-1]])
    hi = np.concatenate([k[1:], [k[-1]]])
    xs = np.sort(np.asarray(x, dtype=float))
    return np.searchsorted(xs, hi, side="right") - np.searchsorted(xs, lo, side="left")


def _column_major(out: np.ndarray) -> tuple[np.ndarray, int]:
    """(flat, ld): a 1-D view of a column-major block ``out``, its columns ``ld`` elements apart
    (a block of a larger array's columns), so that out[i, j] is flat[j * ld + i]."""
    if out.strides[0] != out.itemsize or out.strides[1] % out.itemsize:
        raise ValueError("the Jacobian block must be column-major")
    ld = out.strides[1] // out.itemsize
    n, k = out.shape
    return np.lib.stride_tricks.as_strided(out, shape=((k - 1) * ld + n,),
                                           strides=(out.itemsize,)), ld


@dataclass(frozen=True)
class CurveComponent:
    """A factor of eq. 4 as a flexible curve (``analysis.curves``): the knots fixed, their values
    the parameters. S and E: the value at 0 held (the normalisation), the others >= 0 (``v1``
    ..). A_p: the values are sums of non-negative decrements ``d0`` .. (value_k = d_k + d_{k+1}
    + ...), so A is non-negative and non-increasing for any parameters in the bounds.
    ``params`` holds every parameter's value, ``free`` flags the fitted ones (the others held).
    The same interface as ``Component`` (names, start, bounds, build, with_start) plus
    ``jacobian_into``: d factor / d free parameters in one evaluation, written into the fit's
    Jacobian (``param_jacobian``: the same as an array of its own)."""

    role: str
    knots: tuple[float, ...]
    params: tuple[float, ...]
    free_mask: tuple[bool, ...]
    at_zero: float | None = None          # S, E: the value held at 0 deg
    power: int | None = None

    @property
    def family(self) -> str:
        return AngularCurve.family if self.power is None else AmplitudeCurve.family

    @property
    def _all(self) -> tuple[str, ...]:
        if self.power is None:
            return tuple(f"v{k}" for k in range(1, len(self.knots)))
        return tuple(f"d{k}" for k in range(len(self.knots)))

    @property
    def free(self) -> tuple[str, ...]:
        return tuple(n for n, f in zip(self._all, self.free_mask) if f)

    @property
    def start(self) -> tuple[float, ...]:
        return tuple(v for v, f in zip(self.params, self.free_mask) if f)

    @property
    def bounds(self) -> tuple[tuple[float, float], ...]:
        return tuple((0.0, np.inf) for _ in self.free)

    @property
    def label(self) -> str:
        return self.role if self.power is None else f"amplitude.{self.power}"

    def names(self) -> list[str]:
        return [f"{self.label}.{p}" for p in self.free]

    def _full(self, values) -> np.ndarray:
        full = np.asarray(self.params, dtype=float).copy()
        full[np.asarray(self.free_mask, dtype=bool)] = np.asarray(values, dtype=float)
        return np.maximum(full, 0.0)

    def knot_values(self, values) -> np.ndarray:
        v = self._full(values)
        if self.power is None:
            return np.concatenate([[self.at_zero], v])
        return np.cumsum(v[::-1])[::-1]

    def build(self, values, tolerant: bool = True):
        cls = AngularCurve if self.power is None else AmplitudeCurve
        return cls(self.knots, self.knot_values(values), where=self.label)

    def param_jacobian(self, values, x) -> np.ndarray:
        """d factor(x) / d free parameters, (N, P), for real x (rad or cm) of shape (N,)."""
        x = np.asarray(x, dtype=float).reshape(-1)
        out = np.zeros((x.size, len(self.free)), order="F")
        self.jacobian_into(values, x, np.ones(x.size), out)
        return out

    @cached_property
    def _free_column(self) -> np.ndarray:
        """Knot index -> its free parameter's column, -1 where held (S and E: knot 0 too)."""
        col = np.full(len(self.knots), -1, dtype=np.intp)
        free = np.flatnonzero(np.asarray(self.free_mask, dtype=bool))
        col[free + (1 if self.power is None else 0)] = np.arange(free.size)
        return col

    def jacobian_into(self, values, x, weight, out, rows=None) -> None:
        """``weight * d factor(x) / d free parameters`` into ``out``, a column-major block (rows
        by the free parameters: its rows ``rows`` hold x's in order, its other rows 0; all rows
        when None). Written from the curve's band (``value_band``): S and E move with four knots
        a point; A_p's value_k is the sum of d_k, d_{k+1}, .., so d A / d d_m is the running sum
        of the band up to knot m (the whole band's from its last knot on)."""
        c, V = self.build(values).value_band(x)
        col = self._free_column
        if out.shape[1] == 0:
            return
        flat, ld = _column_major(out)
        if self.power is None:
            out[...] = 0.0
            rows = np.arange(c.shape[0]) if rows is None else np.asarray(rows)
            for k in range(c.shape[1]):
                j = col[c[:, k]]
                keep = j >= 0
                if k == c.shape[1] - 1:           # the last knot's clipped repeat (0) stays out
                    keep &= c[:, k] != c[:, k - 1]
                flat[j[keep] * ld + rows[keep]] = V[keep, k] * weight[keep]
            return
        partial = np.cumsum(V, axis=1)
        last, total = c[:, -1], partial[:, -1] * weight
        if rows is None:
            rows = np.arange(c.shape[0])
        else:                                   # whole columns: the other rows' total is 0
            rows = np.asarray(rows)
            last_all = np.zeros(out.shape[0], dtype=np.intp)
            total_all = np.zeros(out.shape[0])
            last_all[rows], total_all[rows] = last, total
            last, total = last_all, total_all
        for m in np.flatnonzero(col >= 0):      # from the band's last knot on: the whole band
            np.multiply(total, last < m, out=out[:, col[m]])
        for k in range(c.shape[1]):             # inside it, in order: its running sum (a knot
            j = col[c[:, k]]                    # clipped at an end repeats its neighbour's sum)
            keep = j >= 0
            flat[j[keep] * ld + rows[keep]] = partial[keep, k] * weight[keep]

    def with_start(self, values) -> "CurveComponent":
        return CurveComponent(self.role, self.knots, tuple(self._full(values)), self.free_mask,
                              self.at_zero, self.power)

    def params_of(self, model) -> np.ndarray:
        """The free parameters that build ``model`` (a curve on these knots)."""
        v = np.asarray(model.values, dtype=float)
        full = v[1:] if self.power is None else v - np.append(v[1:], 0.0)
        return full[np.asarray(self.free_mask, dtype=bool)]

    def roughness(self):
        """(D, offset): the curve's second differences as D @ free values + offset (rows (K,)
        for S and E, none for A_p), each the divided difference of the knot values times the
        finest spacing squared (about f'' h^2, in the curve's units), mirrored through 0 (the
        curve is even there). A weak prior on them (``calibration.flexible``) carries the
        curve smoothly over knots the entries barely see."""
        if self.power is not None:
            return np.zeros((0, len(self.free))), np.zeros(0)
        x = np.deg2rad(np.asarray(self.knots))
        K = x.size
        xm = np.concatenate([[-x[1]], x])                  # the mirror of knot 1 through 0
        h = np.diff(xm)
        href = float(h.min())
        rows = np.zeros((K - 1, K + 1))
        for k in range(1, K):                              # centred at knot k - 1 of x
            a, b = h[k - 1], h[k]
            rows[k - 1, k - 1] = 1.0 / a
            rows[k - 1, k] = -(1.0 / a + 1.0 / b)
            rows[k - 1, k + 1] = 1.0 / b
            rows[k - 1] *= 2.0 * href * href / (a + b)
        # value vector of xm: (v1, v0, v1, v2, ...): fold the mirror column onto v1
        M = rows[:, 1:].copy()
        M[:, 1] += rows[:, 0]
        full_free = np.asarray(self.free_mask, dtype=bool)
        offset = M[:, 0] * self.at_zero + M[:, 1:][:, ~full_free] @ np.asarray(self.params)[~full_free]
        return M[:, 1:][:, full_free], offset


def component_for(model, role: str, power: int | None = None):
    """A component of ``model``'s own kind with every parameter free: its family's generic one
    (``sensor_component`` ..), or for a curve the curve on its knots (S and E: its value at 0
    held, the normalisation)."""
    if isinstance(model, AngularCurve):
        return CurveComponent(role, model.knots, tuple(model.values[1:]),
                              (True,) * (len(model.knots) - 1), float(model.values[0]))
    if isinstance(model, AmplitudeCurve):
        v = np.asarray(model.values)
        d = v - np.append(v[1:], 0.0)
        return CurveComponent("amplitude", model.knots, tuple(float(x) for x in d),
                              (True,) * len(d), power=power)
    if role == "sensor":
        return sensor_component(model.family)
    if role == "emitter":
        return emitter_component(model.family)
    return amplitude_component(power, model.family)


def curve_component_like(model, role: str, x, power: int | None = None) -> CurveComponent:
    """The flexible component for ``role`` started from ``model`` (a fitted family): S and E on
    ANGLE_KNOTS_DEG with the family's normalisation at 0; A_p on ``amplitude_knots`` over the
    fitted entries' r ``x`` (cm); a value free where MIN_KNOT_SUPPORT entries see its knot
    (``x``: the entries' |angle| (rad) for S and E)."""
    x = np.asarray(x, dtype=float)
    if power is None:
        curve = angular_curve_of(model, ANGLE_KNOTS_DEG)
        at_zero = SENSOR_AT_ZERO if role == "sensor" else EMITTER_AT_ZERO
        support = knot_support(np.deg2rad(ANGLE_KNOTS_DEG), np.abs(x))[1:]
        free = support >= MIN_KNOT_SUPPORT
        values = np.asarray(curve.values[1:], dtype=float)
        if free.any():
            # Past the last knot the fitted entries see, the family was never fitted (its
            # branches may rise there). The sweeps turn each unit through the full circle, so
            # an angle no fitted entry sees is one where every entry was cut, tiny or far
            # below the family: no light is held there, not the family's tail.
            # Where the pattern still shines at the last knot the entries see, the next knot
            # is where it ends, its light below what the cuts keep: free, set by the roughness
            # prior's continuation of the curve from 0 (calibration.flexible). Where it is dark
            # already, a free knot there would only take up the misfit of no light.
            last = int(np.flatnonzero(free)[-1])
            lit = values[last] >= EDGE_LIGHT * at_zero
            values[last + 1:] = 0.0
            free[last + 1:last + 2] = lit
        return CurveComponent(role, ANGLE_KNOTS_DEG, tuple(float(v) for v in values),
                              tuple(bool(f) for f in free), at_zero)
    knots = amplitude_knots(float(x.min()), float(np.quantile(x, AMPLITUDE_LAST_KNOT_QUANTILE)))
    v = np.asarray(amplitude_curve_of(model, knots).values)
    d = np.maximum(v - np.append(v[1:], 0.0), 0.0)
    # d_k moves every value at and before knot k: free where entries see the interval after k
    # (the last: the 1/r^2 tail's level, seen by every entry beyond the last knot but one)
    support = knot_support(knots, x)
    return CurveComponent("amplitude", knots, tuple(float(a) for a in d),
                          tuple(bool(s >= MIN_KNOT_SUPPORT) for s in support), power=power)
