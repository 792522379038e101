"""Model families for the sensor S(alpha), emitter E(beta) and amplitude A(r), and the ModelSet.

Every model is a small frozen value with named parameters and a ``__call__``
that takes numpy arrays (real or complex: branch tests use the real part and no
``abs``, so a complex-step derivative through any model is exact), and a
``value_and_slope(x)`` that gives f(x) and f'(x) together: in closed form for the
published families, by a complex step through ``__call__`` for the others (and for
any subclass that changes ``__call__`` without giving its own slope). The paper
families' breakpoints are solved once per model, on first use. Angles in rad,
distances in cm, intensities in ADC counts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import ClassVar

import numpy as np

from analysis.curves import CURVES, AmplitudeCurve, AngularCurve, curve_from_dict, is_curve
from analysis.errors import InputError
from analysis.observation import (EntryMoments, FirmwareStatistic, Gaussian, ObservationModel,
                                  observation_from_dict)
from analysis.platform import Platform

__all__ = ["Model", "PaperSensor", "PaperEmitter", "Cosine", "SqrtCosine", "CosinePower",
           "OffsetInverseSquare", "InverseSquare", "Exponential", "FAMILIES", "model_from_dict",
           "AngularCurve", "AmplitudeCurve", "CURVES", "is_curve", "MODELS_VERSION",
           "Gaussian", "FirmwareStatistic", "ObservationModel", "EntryMoments",
           "ModelSet"]


def _re(x):
    return np.real(x)


def smallest_positive_root(coeffs_high_first) -> float | None:
    """The smallest positive real root of a polynomial (coefficients highest power first), or
    None when it has none."""
    roots = np.roots(np.asarray(coeffs_high_first, dtype=float))
    real = roots[(np.abs(roots.imag) < 1e-9) & (roots.real > 1e-12)].real
    return float(real.min()) if real.size else None


def _meeting(root, what: str) -> float:
    if root is None:
        raise InputError(f"{what}: the two branches never meet, so there is no breakpoint")
    return root


#: Complex-step size: small enough that h^2 vanishes against any value, large enough not to underflow.
COMPLEX_STEP = 1e-20


def complex_step(f, x):
    """f(x) and f'(x) elementwise for a real function f of one real argument: by a complex
    step, Im f(x + ih) / h, exact to rounding; by a central difference when f refuses complex
    input."""
    x = np.asarray(x)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        y = f(x + 1j * COMPLEX_STEP)
        if np.iscomplexobj(y):
            return np.real(y), np.imag(y) / COMPLEX_STEP
        h = 1e-6 * np.maximum(1.0, np.abs(x))
        return np.real(f(x)), (np.real(f(x + h)) - np.real(f(x - h))) / (2 * h)


class Model:
    """Base: ``family`` names the form; the dataclass fields are the parameters."""

    family: ClassVar[str]
    kind: ClassVar[str]  # "angular" or "amplitude"
    positive: ClassVar[tuple[str, ...]] = ()  # parameters a models file must give > 0
    #: each parameter's unit ("1": dimensionless), for the tables that print them
    units: ClassVar[dict[str, str]] = {}

    def param_unit(self, name: str) -> str:
        """The unit of parameter ``name`` ("1" when dimensionless)."""
        return self.units.get(name, "1")

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # a subclass that changes the function but not its slope gets the complex step
        if "__call__" in cls.__dict__ and "value_and_slope" not in cls.__dict__:
            cls.value_and_slope = Model.value_and_slope

    @property
    def params(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    def to_dict(self) -> dict:
        return {"family": self.family, "params": self.params}

    def value_and_slope(self, x):
        """The model and its derivative at real x (arrays shaped like x): a complex step."""
        return complex_step(self, x)


# --- angular models: S(alpha), E(beta) -------------------------------------------------

@dataclass(frozen=True)
class PaperSensor(Model):
    """Eq. 19 family: c0 - c4 a^4 for |a| < a_b, else k / a^4; a_b where the branches meet."""

    c0: float = 1.0
    c4: float = 1.0
    k: float = 0.125
    family: ClassVar[str] = "paper-sensor"
    units: ClassVar[dict[str, str]] = {"c0": "1", "c4": "rad^-4", "k": "rad^4"}
    kind: ClassVar[str] = "angular"

    @cached_property
    def breakpoint(self) -> float:
        """|a| (rad) where c0 - c4 a^4 = k / a^4 (smallest positive solution; solved once)."""
        # in u = a^4: c4 u^2 - c0 u + k = 0
        u = _meeting(smallest_positive_root([self.c4, -self.c0, self.k]), "sensor model")
        return float(u ** 0.25)

    def __call__(self, a):
        a = np.asarray(a)
        a4 = a * a * a * a
        inside = _re(a) ** 2 < self.breakpoint ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            outer = self.k / np.where(inside, 1.0, a4)
        return np.where(inside, self.c0 - self.c4 * a4, outer)

    def value_and_slope(self, a):
        """S(a) and S'(a) for real a (rad): -4 c4 a^3 inside, -4 k / a^5 outside."""
        a2 = a * a
        inside = a2 < self.breakpoint ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(inside, 1.0, a2 * a2)
            return (np.where(inside, self.c0 - self.c4 * a2 * a2, self.k * inv),
                    np.where(inside, -4.0 * self.c4 * a2 * a, -4.0 * self.k * inv / a))


@dataclass(frozen=True)
class PaperEmitter(Model):
    """Eq. 20 family: c0 + c2 b^2 - c4 b^4 for |b| < b_b, else k / b^4."""

    c0: float = 0.9375
    c2: float = 0.5
    c4: float = 1.0
    k: float = 0.25
    family: ClassVar[str] = "paper-emitter"
    units: ClassVar[dict[str, str]] = {"c0": "1", "c2": "rad^-2", "c4": "rad^-4", "k": "rad^4"}
    kind: ClassVar[str] = "angular"

    @cached_property
    def breakpoint(self) -> float:
        """|b| (rad) where the branches meet (smallest positive solution; solved once)."""
        # in v = b^2: -c4 v^4 + c2 v^3 + c0 v^2 - k = 0
        v = _meeting(smallest_positive_root([-self.c4, self.c2, self.c0, 0.0, -self.k]),
                     "emitter model")
        return float(v ** 0.5)

    def __call__(self, b):
        b = np.asarray(b)
        b2 = b * b
        inside = _re(b2) < self.breakpoint ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            outer = self.k / np.where(inside, 1.0, b2 * b2)
        return np.where(inside, self.c0 + self.c2 * b2 - self.c4 * b2 * b2, outer)

    def value_and_slope(self, b):
        """E(b) and E'(b) for real b (rad): (2 c2 - 4 c4 b^2) b inside, -4 k / b^5 outside."""
        b2 = b * b
        inside = b2 < self.breakpoint ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(inside, 1.0, b2 * b2)
            return (np.where(inside, self.c0 + (self.c2 - self.c4 * b2) * b2, self.k * inv),
                    np.where(inside, (2.0 * self.c2 - 4.0 * self.c4 * b2) * b, -4.0 * self.k * inv / b))


def _cos_lobe(x):
    """cos(x) in the front half-plane, 0 behind (|x| >= pi/2)."""
    x = np.asarray(x)
    c = np.cos(x)
    return np.where(_re(c) > 0, c, 0.0)


@dataclass(frozen=True)
class Cosine(Model):
    """Stand-in: scale * cos(x), zero behind."""

    scale: float = 1.0
    family: ClassVar[str] = "cos"
    kind: ClassVar[str] = "angular"

    def __call__(self, x):
        return self.scale * _cos_lobe(x)

    def value_and_slope(self, x):
        """scale cos(x) and -scale sin(x) in front, 0 behind (real x, rad)."""
        c = np.cos(x)
        front = c > 0
        return np.where(front, self.scale * c, 0.0), np.where(front, -self.scale * np.sin(x), 0.0)


@dataclass(frozen=True)
class SqrtCosine(Model):
    """Stand-in: scale * sqrt(cos(x)), zero behind (the paper's Fig. 4 dashed line)."""

    scale: float = 1.0
    family: ClassVar[str] = "sqrt-cos"
    kind: ClassVar[str] = "angular"

    def __call__(self, x):
        c = _cos_lobe(x)
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.scale * np.where(_re(c) > 0, np.sqrt(np.where(_re(c) > 0, c, 1.0)), 0.0)


@dataclass(frozen=True)
class CosinePower(Model):
    """Stand-in: scale * cos(x)^m, zero behind."""

    scale: float = 1.0
    m: float = 1.0
    family: ClassVar[str] = "cos-power"
    kind: ClassVar[str] = "angular"

    def __call__(self, x):
        c = _cos_lobe(x)
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.scale * np.where(_re(c) > 0, np.where(_re(c) > 0, c, 1.0) ** self.m, 0.0)


# --- amplitude models: A(r) and its inverse --------------------------------------------

@dataclass(frozen=True)
class OffsetInverseSquare(Model):
    """Eq. 21 family: A(r) = a / (r - r0)^2 + c; inverse r0 + sqrt(a / (lam - c)).

    The law holds only for r > r0: A is +inf at and inside r0 (no physical meaning there).
    """

    a: float = 14000.0
    r0: float = 3.0
    c: float = -1.0
    family: ClassVar[str] = "offset-inverse-square"
    units: ClassVar[dict[str, str]] = {"a": "counts cm^2", "r0": "cm", "c": "counts"}
    positive: ClassVar[tuple[str, ...]] = ("a",)
    kind: ClassVar[str] = "amplitude"

    def __call__(self, r):
        r = np.asarray(r)
        outside = _re(r) > self.r0
        with np.errstate(divide="ignore", invalid="ignore"):
            value = self.a / ((np.where(outside, r, self.r0 + 1.0) - self.r0) ** 2) + self.c
        return np.where(outside, value, np.inf)

    def value_and_slope(self, r):
        """A(r) and A'(r) = -2 a / (r - r0)^3 for real r (cm); the law's expression also inside
        r0 (finite there, where ``__call__`` says +inf), so that a step may cross the pole."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / (r - self.r0)
            q = self.a * inv * inv
            return q + self.c, -2.0 * q * inv

    def inverse(self, lam):
        """r (cm) for intensity lam; NaN where lam <= c (no distance gives it)."""
        lam = np.asarray(lam, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = self.a / (lam - self.c)
            return np.where((lam > self.c) & np.isfinite(x), self.r0 + np.sqrt(np.where(x > 0, x, np.nan)), np.nan)


@dataclass(frozen=True)
class InverseSquare(Model):
    """Stand-in: A(r) = a / r^2."""

    a: float = 14000.0
    family: ClassVar[str] = "inverse-square"
    units: ClassVar[dict[str, str]] = {"a": "counts cm^2"}
    positive: ClassVar[tuple[str, ...]] = ("a",)
    kind: ClassVar[str] = "amplitude"

    def __call__(self, r):
        r = np.asarray(r)
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.a / (r * r)

    def inverse(self, lam):
        lam = np.asarray(lam, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(lam > 0, np.sqrt(self.a / np.where(lam > 0, lam, 1.0)), np.nan)


@dataclass(frozen=True)
class Exponential(Model):
    """Stand-in: A(r) = a * exp(-r / s)."""

    a: float = 1000.0
    s: float = 5.0
    family: ClassVar[str] = "exp"
    units: ClassVar[dict[str, str]] = {"a": "counts", "s": "cm"}
    positive: ClassVar[tuple[str, ...]] = ("a", "s")
    kind: ClassVar[str] = "amplitude"

    def __call__(self, r):
        return self.a * np.exp(-np.asarray(r) / self.s)

    def inverse(self, lam):
        lam = np.asarray(lam, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(lam > 0, -self.s * np.log(np.where(lam > 0, lam, 1.0) / self.a), np.nan)


FAMILIES: dict[str, type[Model]] = {
    cls.family: cls
    for cls in (PaperSensor, PaperEmitter, Cosine, SqrtCosine, CosinePower,
                OffsetInverseSquare, InverseSquare, Exponential)
}


def model_from_dict(d: dict, where: str = "model", kind: str | None = None) -> Model:
    """Build a model from ``{"family": ..., "params": {...}}`` (a flexible curve: ``{"family":
    "curve-angular" | "curve-amplitude", "knots_deg" | "knots_cm": [...], "values": [...]}``,
    ``analysis.curves``); errors name ``where``. ``kind``: "angular" or "amplitude", the kind
    a curve must be where it is read."""
    if not isinstance(d, dict) or "family" not in d:
        raise InputError(f"{where}: expected a table with 'family' and 'params'")
    fam = d["family"]
    if isinstance(fam, str) and fam in CURVES:
        if kind is not None and CURVES[fam].kind != kind:
            raise InputError(f"{where}: {fam} is not an {kind} model")
        return curve_from_dict(d, where)
    if not isinstance(fam, str) or fam not in FAMILIES:
        known = ", ".join(sorted([*FAMILIES, *CURVES]))
        raise InputError(f"{where}: unknown family {fam!r} (known: {known})")
    cls = FAMILIES[fam]
    params = d.get("params", {})
    if not isinstance(params, dict):
        raise InputError(f"{where}: params must be a table of numbers, got {params!r}")
    names = [f.name for f in fields(cls)]
    unknown = set(params) - set(names)
    if unknown:
        raise InputError(f"{where}: unknown parameter(s) {sorted(unknown)} for {fam}")
    vals = {}
    for k, v in params.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise InputError(f"{where}: parameter {k} must be a finite number, got {v!r}")
        vals[k] = float(v)
        if k in cls.positive and not v > 0:
            raise InputError(f"{where}: parameter {k} must be > 0, got {v!r}")
    model = cls(**vals)
    if hasattr(model, "breakpoint"):
        model.breakpoint  # noqa: B018  (raises when the branches never meet)
    return model


#: models.json's format version: 1 while every model is one of the parametric families and
#: the units carry no emitter offsets (any reader since the format began reads it), 2 when a
#: flexible curve or ``units.emitter_offset_deg`` is in it (a reader of version 1 knows
#: neither, and would drop the offsets unseen). Every reader reads every version up to its own.
MODELS_VERSION = 2


# --- noise: the observation model ----------------------------------------------------------



# --- the set of models an estimator uses -------------------------------------------------

def _per_unit(values, n: int, what: str, default: float):
    if values is None:
        return None
    items = values if isinstance(values, (list, tuple, np.ndarray)) else [values]
    if not all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in items):
        raise InputError(f"units: {what} must be {n} finite numbers, got {values!r}")
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise InputError(f"units: {what} must be {n} finite numbers, got {values!r}")
    if np.allclose(arr, default):
        return None
    return arr


@dataclass(frozen=True)
class ModelSet:
    """Sensor, emitter, amplitude (per emitter power byte) and observation models of one
    platform.

    ``noise`` is the observation model, the distribution of a reported entry at noise-free
    intensity lam (``analysis.observation``: `Gaussian`, the paper's entry model, or
    `FirmwareStatistic`, the 2013 firmware's max - min of its readings).
    """

    platform: Platform
    sensor_model: Model
    emitter_model: Model
    amplitude_models: dict[int, Model]
    noise: ObservationModel = field(default_factory=Gaussian)
    adc_ceiling: float | None = None
    sensor_gain: np.ndarray | None = None
    emitter_gain: np.ndarray | None = None
    sensor_offset_rad: np.ndarray | None = None
    emitter_offset_rad: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def sensor(self, alpha):
        """S(alpha), alpha in rad."""
        return self.sensor_model(alpha)

    def emitter(self, beta):
        """E(beta), beta in rad."""
        return self.emitter_model(beta)

    def _amp(self, power: int) -> Model:
        try:
            return self.amplitude_models[int(power)]
        except KeyError:
            raise InputError(f"no amplitude model for emitter power {power} "
                             f"(have {sorted(self.amplitude_models)})") from None

    def amplitude(self, r, power: int = 255):
        """A(r) in counts, r in cm."""
        return self._amp(power)(r)

    def inverse_amplitude(self, lam, power: int = 255):
        """A^-1(lam) in cm; NaN where no distance gives lam."""
        return self._amp(power).inverse(lam)

    #: The moments' type (``analysis.observation.EntryMoments``), also reachable from here.
    EntryMoments: ClassVar[type] = EntryMoments

    @property
    def observation(self) -> ObservationModel:
        """The observation model (the same object as ``noise``)."""
        return self.noise

    def noise_sigma(self, lam):
        """sd (counts) of a reported entry at noise-free intensity lam."""
        return self.noise.sd(lam)

    def entry_mean(self, lam):
        """Mean (counts) of a reported entry at noise-free intensity lam (lam itself only for
        the Gaussian model)."""
        return self.noise.mean(lam)

    def entry_moments(self, lam) -> EntryMoments:
        """Mean, d mean / d lam, sd (= noise_sigma) and d sd / d lam of a reported entry at
        noise-free intensity lam (arrays shaped like lam, counts)."""
        return self.noise.moments(lam)

    @property
    def powers(self) -> list[int]:
        return sorted(self.amplitude_models)

    def to_dict(self) -> dict:
        d = {
            "format": "droplet-rig/models",
            "version": 2 if self.emitter_offset_rad is not None or any(
                is_curve(m) for m in (self.sensor_model, self.emitter_model,
                                      *self.amplitude_models.values())) else 1,
            "platform": self.platform.to_dict(),
            "sensor": self.sensor_model.to_dict(),
            "emitter": self.emitter_model.to_dict(),
            "amplitude": {str(p): m.to_dict() for p, m in sorted(self.amplitude_models.items())},
            "observation": self.noise.to_dict(),
            "adc_ceiling": self.adc_ceiling,
        }
        if isinstance(self.noise, Gaussian):
            d["noise"] = self.noise.to_noise_dict()     # the table readers before "observation" know
        units = {}
        if self.sensor_gain is not None:
            units["sensor_gain"] = [float(x) for x in self.sensor_gain]
        if self.emitter_gain is not None:
            units["emitter_gain"] = [float(x) for x in self.emitter_gain]
        if self.sensor_offset_rad is not None:
            units["sensor_offset_deg"] = [float(np.rad2deg(x)) for x in self.sensor_offset_rad]
        if self.emitter_offset_rad is not None:
            units["emitter_offset_deg"] = [float(np.rad2deg(x)) for x in self.emitter_offset_rad]
        if units:
            d["units"] = units
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "models") -> "ModelSet":
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a JSON object")
        for key in ("sensor", "emitter", "amplitude"):
            if key not in d:
                raise InputError(f"{where}: missing '{key}'")
        version = d.get("version", 1)
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise InputError(f"{where}: version must be a positive integer, got {version!r}")
        if version > MODELS_VERSION:
            raise InputError(f"{where}: format version {version} is newer than this droplet-rig "
                             f"reads ({MODELS_VERSION})")
        try:
            platform = Platform.from_dict(d["platform"]) if "platform" in d else Platform.droplet()
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        amp = d["amplitude"]
        if not isinstance(amp, dict) or not amp:
            raise InputError(f"{where}: 'amplitude' must map power bytes to models")
        amps = {}
        for p, m in amp.items():
            try:
                pw = int(p)
            except ValueError:
                raise InputError(f"{where}: amplitude power {p!r} is not an integer") from None
            if not 0 <= pw <= 255:
                raise InputError(f"{where}: amplitude power {pw} outside 0-255")
            amps[pw] = model_from_dict(m, f"{where}: amplitude.{p}", "amplitude")
        ceiling = d.get("adc_ceiling")
        if ceiling is not None and (isinstance(ceiling, bool) or not isinstance(ceiling, (int, float))
                                    or not np.isfinite(ceiling) or ceiling <= 0):
            raise InputError(f"{where}: adc_ceiling must be a positive number or null, got {ceiling!r}")
        units = {} if d.get("units") is None else d["units"]
        if not isinstance(units, dict):
            raise InputError(f"{where}: units must be a table, got {units!r}")
        offs = units.get("sensor_offset_deg")
        eoffs = units.get("emitter_offset_deg")
        known = {"format", "version", "platform", "sensor", "emitter", "amplitude", "noise",
                 "observation", "adc_ceiling", "units"}
        if "observation" in d:
            observation = observation_from_dict(d["observation"], f"{where}: observation")
        else:                                   # a file from before the observation model
            observation = Gaussian.from_dict(d.get("noise", {}) or {}, f"{where}: noise")
        return cls(
            platform=platform,
            sensor_model=model_from_dict(d["sensor"], f"{where}: sensor", "angular"),
            emitter_model=model_from_dict(d["emitter"], f"{where}: emitter", "angular"),
            amplitude_models=amps,
            noise=observation,
            adc_ceiling=None if ceiling is None else float(ceiling),
            sensor_gain=_per_unit(units.get("sensor_gain"), platform.n, f"sensor_gain ({where})", 1.0),
            emitter_gain=_per_unit(units.get("emitter_gain"), platform.n, f"emitter_gain ({where})", 1.0),
            sensor_offset_rad=None if offs is None else _per_unit(
                np.deg2rad(_per_unit(offs, platform.n, f"sensor_offset_deg ({where})", np.nan)),
                platform.n, "sensor_offset_deg", 0.0),
            emitter_offset_rad=None if eoffs is None else _per_unit(
                np.deg2rad(_per_unit(eoffs, platform.n, f"emitter_offset_deg ({where})", np.nan)),
                platform.n, "emitter_offset_deg", 0.0),
            extra={k: v for k, v in d.items() if k not in known},
        )

    @classmethod
    def published(cls) -> "ModelSet":
        """The Droplet's published constants (eqs. 19-22 and the low-power model)."""
        ref = resources.files("droplet_data") / "models" / "droplet-2013.json"
        return cls.from_dict(json.loads(ref.read_text()), "published models")

    @classmethod
    def load(cls, path: str | Path | None) -> "ModelSet":
        """Read a models.json file (None: the published constants); clear errors for bad files."""
        if path is None:
            return cls.published()
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise InputError(f"models file {p}: not UTF-8 text (byte {exc.start})") from None
        except OSError as exc:
            raise InputError(f"cannot read models file {p}: {exc.strerror or exc}") from None
        try:
            d = json.loads(text, parse_constant=_reject_constant)
        except ValueError as exc:
            raise InputError(f"models file {p} is not valid JSON: {exc}") from None
        return cls.from_dict(d, f"models file {p.name}")


def _reject_constant(name):
    raise ValueError(f"{name} is not allowed")
