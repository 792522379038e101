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
