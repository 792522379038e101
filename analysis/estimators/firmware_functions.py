"""The model functions a models.json gives the 2013 firmware, in single precision.

``Range_Algorithms.c`` (cu-droplet 264557f) calls ``sensor_model``, ``emitter_model`` and
``inverse_amplitude_model`` (and defines ``amplitude_model``) as ``float`` functions. The
firmware's own definitions are `droplet_firmware.range_algorithms.SHIPPED`; this module holds
the other set, `exported(models)`: the functions `calibration.firmware_export` writes into a
C file for a models.json, each operation rounded to float32 in the order the generated C
performs it, so that the estimator with ``--models`` computes exactly what the rebuilt
firmware does. The branch tests are the models' own breakpoints on ``fabsf``; the shapes and
amplitudes only (the firmware has no place for per-unit gains or sensor offsets). The flexible
curves (PCHIP tables) are in `analysis.estimators.firmware_pchip`.

Every function takes and returns np.float32 arrays. ``integer_abs`` says whether a NaN angle
reaches C's ``abs()`` (converting NaN to int is undefined behaviour in C).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.errors import InputError
from droplet_firmware.range_algorithms import F, f32


def c_float(v) -> str:
    """A C float literal that reads back as exactly the float32 value v."""
    v = float(F(v))
    if v == 0.0:
        return "0.0f"
    return "%.9ef" % v


# --- curves the exporter can write ----------------------------------------------------------
# Each curve is one float32 program: ``evaluate`` (numpy) and ``c_body`` (C statements) perform
# the same operations in the same order, so both round identically.

class Curve:
    def evaluate(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def c_body(self, x: str) -> list[str]:
        """C statements computing the value of variable ``x`` and returning it."""
        raise NotImplementedError

    def c_tables(self, name: str) -> list[str]:
        """File-scope declarations (program-memory tables) the body uses."""
        return []


@dataclass(frozen=True)
class PaperSensorCurve(Curve):
    c0: float
    c4: float
    k: float
    bp: float

    def evaluate(self, x):
        x = f32(x)
        x2 = x * x
        x4 = x2 * x2
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return np.where(np.abs(x) < F(self.bp), F(self.c0) - F(self.c4) * x4, F(self.k) / x4)

    def c_body(self, x):
        return [f"float x2 = {x} * {x};", "float x4 = x2 * x2;",
                f"if (fabsf({x}) < {c_float(self.bp)}) return {c_float(self.c0)} - {c_float(self.c4)} * x4;",
                f"return {c_float(self.k)} / x4;"]


@dataclass(frozen=True)
class PaperEmitterCurve(Curve):
    c0: float
    c2: float
    c4: float
    k: float
    bp: float

    def evaluate(self, x):
        x = f32(x)
        x2 = x * x
        x4 = x2 * x2
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inner = (F(self.c0) + F(self.c2) * x2) - F(self.c4) * x4
            return np.where(np.abs(x) < F(self.bp), inner, F(self.k) / x4)

    def c_body(self, x):
        return [f"float x2 = {x} * {x};", "float x4 = x2 * x2;",
                f"if (fabsf({x}) < {c_float(self.bp)}) "
                f"return ({c_float(self.c0)} + {c_float(self.c2)} * x2) - {c_float(self.c4)} * x4;",
                f"return {c_float(self.k)} / x4;"]


@dataclass(frozen=True)
class CosineCurve(Curve):
    """scale * cos(x)^m in front (cos > 0), 0 behind; m = 1 plain, 0.5 a square root."""

    scale: float
    m: float

    def evaluate(self, x):
        c = np.cos(f32(x))
        with np.errstate(invalid="ignore", divide="ignore"):
            if self.m == 1.0:
                v = c
            elif self.m == 0.5:
                v = np.sqrt(np.where(c > 0, c, F(1)))
            else:
                v = np.power(np.where(c > 0, c, F(1)), F(self.m))
        return np.where(c > 0, F(self.scale) * v, F(0))

    def c_body(self, x):
        v = {1.0: "c", 0.5: "sqrtf(c)"}.get(self.m, f"powf(c, {c_float(self.m)})")
        return [f"float c = cosf({x});",
                f"if (c > 0.0f) return {c_float(self.scale)} * {v};", "return 0.0f;"]


@dataclass(frozen=True)
class TableCurve(Curve):
    """A tabulated curve: knots xs (increasing), values ys, linear interpolation between
    them and the end values beyond them. Written as program-memory tables."""

    xs: tuple
    ys: tuple
    even: bool = False     # an angular curve: evaluated at |x|

    def evaluate(self, x):
        x = f32(x)
        xs, ys = f32(self.xs), f32(self.ys)
        u = np.abs(x) if self.even else x
        i = np.clip(np.searchsorted(xs, u, side="right") - 1, 0, len(xs) - 2)
        x0, x1, y0, y1 = xs[i], xs[i + 1], ys[i], ys[i + 1]
        with np.errstate(invalid="ignore"):
            t = (u - x0) / (x1 - x0)
            y = y0 + t * (y1 - y0)
        y = np.where(u <= xs[0], ys[0], np.where(u >= xs[-1], ys[-1], y))
        return np.where(np.isnan(u), u, y)

    def c_tables(self, name):
        n = len(self.xs)
        fx = ", ".join(c_float(v) for v in self.xs)
        fy = ", ".join(c_float(v) for v in self.ys)
        return [f"static const float {name}_x[{n}] RNB_PROGMEM = {{{fx}}};",
                f"static const float {name}_y[{n}] RNB_PROGMEM = {{{fy}}};"]

    def c_body(self, x, name="t"):
        u = f"fabsf({x})" if self.even else x
        n = len(self.xs)
        return [f"float u = {u};",
                "if (u != u) return u;",
                f"if (u <= RNB_READ(&{name}_x[0])) return RNB_READ(&{name}_y[0]);",
                f"if (u >= RNB_READ(&{name}_x[{n - 1}])) return RNB_READ(&{name}_y[{n - 1}]);",
                "uint8_t i = 0;",
                f"while (i < {n - 2} && RNB_READ(&{name}_x[i + 1]) <= u) i++;",
                f"float x0 = RNB_READ(&{name}_x[i]), x1 = RNB_READ(&{name}_x[i + 1]);",
                f"float y0 = RNB_READ(&{name}_y[i]), y1 = RNB_READ(&{name}_y[i + 1]);",
                "float t = (u - x0) / (x1 - x0);",
                "return y0 + t * (y1 - y0);"]


# --- amplitude curves: the forward law and its inverse ---------------------------------------

@dataclass(frozen=True)
class OffsetInverseSquareCurve:
    a: float
    r0: float
    c: float

    def forward(self, r):
        r = f32(r)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            d = r - F(self.r0)
            return np.where(r > F(self.r0), F(self.a) / (d * d) + F(self.c), F(np.inf))

    def inverse(self, lam):
        lam = f32(lam)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            x = F(self.a) / (lam - F(self.c))
            ok = (lam > F(self.c)) & (x > F(0)) & (x <= F(np.finfo(F).max))
            return np.where(ok, F(self.r0) + np.sqrt(np.where(ok, x, F(1))), F(np.nan))

    def c_forward(self, r):
        return [f"if (!({r} > {c_float(self.r0)})) return INFINITY;",
                f"float d = {r} - {c_float(self.r0)};",
                f"return {c_float(self.a)} / (d * d) + {c_float(self.c)};"]

    def c_inverse(self, v):
        return [f"float x = {c_float(self.a)} / ({v} - {c_float(self.c)});",
                f"if ({v} > {c_float(self.c)} && x > 0.0f && x <= FLT_MAX) "
                f"return {c_float(self.r0)} + sqrtf(x);",
                "return NAN;"]


@dataclass(frozen=True)
class InverseSquareCurve:
    a: float

    def forward(self, r):
        r = f32(r)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return F(self.a) / (r * r)

    def inverse(self, lam):
        lam = f32(lam)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return np.where(lam > F(0), np.sqrt(F(self.a) / np.where(lam > F(0), lam, F(1))),
                            F(np.nan))

    def c_forward(self, r):
        return [f"return {c_float(self.a)} / ({r} * {r});"]

    def c_inverse(self, v):
        return [f"if ({v} > 0.0f) return sqrtf({c_float(self.a)} / {v});", "return NAN;"]


@dataclass(frozen=True)
class ExponentialCurve:
    a: float
    s: float

    def forward(self, r):
        r = f32(r)
        with np.errstate(over="ignore", under="ignore"):
            return F(self.a) * np.exp(-r / F(self.s))

    def inverse(self, lam):
        lam = f32(lam)
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(lam > F(0), lam, F(1)) / F(self.a)
            return np.where(lam > F(0), F(-self.s) * np.log(q), F(np.nan))

    def c_forward(self, r):
        return [f"return {c_float(self.a)} * expf(-{r} / {c_float(self.s)});"]

    def c_inverse(self, v):
        return [f"if ({v} > 0.0f) return {c_float(-self.s)} * logf({v} / {c_float(self.a)});",
                "return NAN;"]


def angular_curve(model, what: str) -> Curve:
    """The float32 program of an angular model; InputError for a kind that cannot be emitted."""
    from analysis.curves import AngularCurve
    from analysis.estimators.firmware_pchip import PchipAngularCurve
    from analysis.models import Cosine, CosinePower, PaperEmitter, PaperSensor, SqrtCosine
    if isinstance(model, PaperSensor):
        return PaperSensorCurve(model.c0, model.c4, model.k, model.breakpoint)
    if isinstance(model, PaperEmitter):
        return PaperEmitterCurve(model.c0, model.c2, model.c4, model.k, model.breakpoint)
    if isinstance(model, Cosine):
        return CosineCurve(model.scale, 1.0)
    if isinstance(model, SqrtCosine):
        return CosineCurve(model.scale, 0.5)
    if isinstance(model, CosinePower):
        return CosineCurve(model.scale, model.m)
    if isinstance(model, AngularCurve):
        return PchipAngularCurve(model, what)
    table = getattr(model, "firmware_table", None)
    if callable(table):
        xs, ys, interpolation = table()
        if interpolation != "linear":
            raise InputError(f"{what}: the {model.family} model interpolates {interpolation!r}; "
                             "only a linear table can be written for the firmware")
        return TableCurve(tuple(float(v) for v in xs), tuple(float(v) for v in ys), even=True)
    raise InputError(f"{what}: cannot write the {model.family!r} model as firmware C "
                     "(no single-precision form for this model kind)")


def amplitude_curve(model, what: str):
    """The float32 forward/inverse program of an amplitude model; InputError when unsupported."""
    from analysis.curves import AmplitudeCurve
    from analysis.estimators.firmware_pchip import PchipAmplitudeCurve
    from analysis.models import Exponential, InverseSquare, OffsetInverseSquare
    if isinstance(model, AmplitudeCurve):
        return PchipAmplitudeCurve(model, what)
    if isinstance(model, OffsetInverseSquare):
        return OffsetInverseSquareCurve(model.a, model.r0, model.c)
    if isinstance(model, InverseSquare):
        return InverseSquareCurve(model.a)
    if isinstance(model, Exponential):
        return ExponentialCurve(model.a, model.s)
    raise InputError(f"{what}: cannot write the {model.family!r} amplitude model as firmware C "
                     "(no single-precision form for this model kind)")


class Exported:
    """The four functions a generated rnb_models.c defines for one ModelSet."""

    integer_abs = False
    name = "models"

    def __init__(self, models):
        self.sensor_curve = angular_curve(models.sensor_model, "sensor model")
        self.emitter_curve = angular_curve(models.emitter_model, "emitter model")
        self.amplitude_curves = {int(p): amplitude_curve(m, f"amplitude model at power {p}")
                                 for p, m in sorted(models.amplitude_models.items())}
        self.powers = tuple(self.amplitude_curves)

    def sensor(self, alpha):
        return self.sensor_curve.evaluate(alpha)

    def emitter(self, beta):
        return self.emitter_curve.evaluate(beta)

    def inverse(self, x, power: int):
        curve = self.amplitude_curves.get(int(power))
        return np.zeros_like(f32(x)) if curve is None else curve.inverse(x)

    def amplitude(self, r, power: int):
        curve = self.amplitude_curves.get(int(power))
        return np.zeros_like(f32(r)) if curve is None else curve.forward(r)


def exported(models) -> Exported:
    """The generated file's functions for `models` (InputError for a model it cannot hold)."""
    return Exported(models)
