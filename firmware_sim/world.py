"""World profile: the emulator's physics truth, loaded from TOML and validated.

A world is a frozen value (`World`) built from a nested mapping, usually a TOML
file (`load_world`). Every key has a default, so an empty file is the paper's
Droplet world. Every mistake raises `WorldError` naming the key:
``[noise] sigma: must be >= 0, got -1``. docs/world.md documents every key.

Units: lengths in cm (the gantry's encoder in mm, as GRBL speaks), angles in
degrees in the file and radians in derived properties, brightness in ADC counts.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = [
    "WorldError",
    "UntabulatedPowerError",
    "Platform",
    "SensorModel",
    "EmitterModel",
    "AmplitudeModel",
    "Noise",
    "Adc",
    "Ir",
    "DropletFirmware",
    "FIRMWARES",
    "Units",
    "GantryMount",
    "DeviceFaults",
    "GantryFaults",
    "Faults",
    "World",
    "load_world",
    "default_world_path",
    "sensor_breakpoint",
    "emitter_breakpoint",
]

DEFAULT_WORLD_NAME = "droplet-2013.toml"


class WorldError(ValueError):
    """A bad world profile; the message names the key (``[section] key: ...``)."""


class UntabulatedPowerError(ValueError):
    """The world has no amplitude table for the requested power byte."""


# --------------------------------------------------------------------------
# breakpoints of the piecewise models


def _smallest_positive_root(coeffs: list[float]) -> float | None:
    """Smallest positive real root of a polynomial (numpy order: highest first)."""
    c = np.trim_zeros(np.asarray(coeffs, dtype=float), "f")
    if c.size < 2:
        return None
    roots = np.roots(c)
    real = [r.real for r in roots if abs(r.imag) <= 1e-9 * max(1.0, abs(r)) and r.real > 1e-12]
    return min(real) if real else None


def sensor_breakpoint(c0: float, c4: float, k: float) -> float | None:
    """Angle a_b (rad) where c0 - c4 a^4 meets k / a^4; None if never.

    Solves c0 a^4 - c4 a^8 = k for its smallest positive root (u = a^4:
    c4 u^2 - c0 u + k = 0). Published (1, 1, 1/8) gives 0.6186.
    """
    u = _smallest_positive_root([-c4, c0, -k])
    return None if u is None else u ** 0.25


def emitter_breakpoint(c0: float, c2: float, c4: float, k: float) -> float | None:
    """Angle b_b (rad) where c0 + c2 b^2 - c4 b^4 meets k / b^4; None if never.

    Solves c0 b^4 + c2 b^6 - c4 b^8 = k (v = b^2: -c4 v^4 + c2 v^3 + c0 v^2 - k
    = 0), smallest positive root. Published (0.9375, 0.5, 1, 0.25) gives 0.7205.
    """
    v = _smallest_positive_root([-c4, c2, c0, 0.0, -k])
    return None if v is None else math.sqrt(v)


# --------------------------------------------------------------------------
# value types


@dataclass(frozen=True)
class Platform:
    """Robot geometry: n sensors/emitters at `angles_deg`, on a circle of radius cm."""

    n: int = 6
    sensor_radius_cm: float = 2.0
    angles_deg: tuple[float, ...] = (-30.0, -90.0, -150.0, 150.0, 90.0, 30.0)
    body_diameter_cm: float = 4.4

    @property
    def angles_rad(self) -> np.ndarray:
        """Sensor/emitter k direction psi_k (rad), shape (n,)."""
        return np.deg2rad(np.asarray(self.angles_deg, dtype=float))


@dataclass(frozen=True)
class SensorModel:
    """S(a) = c0 - c4 a^4 for |a| < breakpoint, k / a^4 outside (a in rad)."""

    c0: float = 1.0
    c4: float = 1.0
    k: float = 0.125
    breakpoint: float = field(init=False, compare=False)

    def __post_init__(self) -> None:
        b = sensor_breakpoint(self.c0, self.c4, self.k)
        object.__setattr__(self, "breakpoint", float("nan") if b is None else b)


@dataclass(frozen=True)
class EmitterModel:
    """E(b) = c0 + c2 b^2 - c4 b^4 for |b| < breakpoint, k / b^4 outside."""

    c0: float = 0.9375
    c2: float = 0.5
    c4: float = 1.0
    k: float = 0.25
    breakpoint: float = field(init=False, compare=False)

    def __post_init__(self) -> None:
        b = emitter_breakpoint(self.c0, self.c2, self.c4, self.k)
        object.__setattr__(self, "breakpoint", float("nan") if b is None else b)


@dataclass(frozen=True)
class AmplitudeModel:
    """A(r) = a / (r - r0)^2 + c (counts, r in cm) at emitter power byte `power`."""

    power: int
    a: float
    r0: float
    c: float


@dataclass(frozen=True)
class Noise:
    """Measurement noise: model "firmware" (ADC pipeline) or "gaussian" (per entry).

    sigma: counts; per ADC conversion for "firmware", per matrix entry for
    "gaussian".
    """

    model: str = "firmware"
    sigma: float = 1.6


@dataclass(frozen=True)
class Adc:
    """Sensor readings: ambient level, clip ceiling and the differential offset (counts)."""

    ceiling: int = 199
    ambient: float = 20.0
    offset: int = 72

    @property
    def floor(self) -> int:
        """Lowest reading: 0, or offset - 128 if the signed ADC clips higher."""
        return max(0, self.offset - 128)


@dataclass(frozen=True)
class Ir:
    """IR link: probability a range request is unheard; the two robots' ids."""

    loss: float = 0.03
    tx_id: int = 0x8F6D
    rx_id: int = 0x4A3B


FIRMWARES = ("264557f", "extended")


@dataclass(frozen=True)
class DropletFirmware:
    """Which console RX runs, and how often its 2013 IR diagnostics fire (264557f only).

    firmware: "264557f" (cu-droplet commit 264557f, the paper's build, exactly) or
    "extended" (that build plus this project's documented commands). The rates are
    not in the source (they depend on the room's IR traffic): probabilities per
    request try (`ir_glitch`: a stray IR byte with bad packet flags prints ``#ERRn#``;
    `tx_busy`: OK_to_send finds a transmitter busy and the request is abandoned;
    `rx_stuck`: a receiver stays busy for 21 polls, ``IR fixed busy !!!``) and per
    measurement (`stray_message`: another robot's IR message is echoed).
    """

    firmware: str = "264557f"
    ir_glitch: float = 0.0
    tx_busy: float = 0.0
    rx_stuck: float = 0.0
    stray_message: float = 0.0


@dataclass(frozen=True)
class Units:
    """Per-unit deviations: gain of RX sensor i / TX emitter j, RX sensor skew (deg)."""

    sensor_gain: tuple[float, ...] = (1.0,) * 6
    emitter_gain: tuple[float, ...] = (1.0,) * 6
    sensor_skew_deg: tuple[float, ...] = (0.0,) * 6

    @property
    def sensor_skew_rad(self) -> np.ndarray:
        """Skew of each RX sensor's pointing direction (rad), shape (n,)."""
        return np.deg2rad(np.asarray(self.sensor_skew_deg, dtype=float))


@dataclass(frozen=True)
class GantryMount:
    """How the gantry's machine coordinates map to the pose (docs/architecture.md).

    R_cm = r_at_home_cm + X_mm / 10; a_rx_deg = Y - rx_zero_deg;
    a_tx_deg = Z - tx_zero_deg. `settings`: GRBL `$n` overrides as
    ((n, value), ...) sorted by n; `settings_map` gives a dict.
    """

    r_at_home_cm: float = 31.0
    rx_zero_deg: float = -360.0
    tx_zero_deg: float = -360.0
    encoder_resolution_mm: float = 0.5
    settings: tuple[tuple[int, float], ...] = ()
    grbl_build: str = "stock"     # or "force_set_origin": GRBL built with HOMING_FORCE_SET_ORIGIN

    @property
    def settings_map(self) -> dict[int, float]:
        """The `$n` overrides as {n: value}."""
        return dict(self.settings)


@dataclass(frozen=True)
class DeviceFaults:
    """Serial-line faults of one device (probabilities per byte / line / command)."""

    serial_drop: float = 0.0
    serial_corrupt: float = 0.0
    reply_delay_prob: float = 0.0
    reply_delay_s: float = 0.0
    reply_loss: float = 0.0
    port_vanish: float = 0.0
    port_return_s: float = 1.0


@dataclass(frozen=True)
class GantryFaults(DeviceFaults):
    """Gantry faults: the serial ones plus missed steps and spurious limit hits."""

    missed_steps: float = 0.0
    missed_steps_mm: float = 0.5
    limit_hit: float = 0.0


@dataclass(frozen=True)
class Faults:
    """Fault injection settings, parsed here and applied by firmware_sim.faults."""

    droplet: DeviceFaults = DeviceFaults()
    gantry: GantryFaults = GantryFaults()


def _published_amplitude() -> tuple[AmplitudeModel, ...]:
    return (
        AmplitudeModel(power=250, a=1100.0, r0=4.0, c=12.5),
        AmplitudeModel(power=255, a=14000.0, r0=3.0, c=-1.0),
    )


@dataclass(frozen=True)
class World:
    """A whole world profile. Build with `World.from_dict` or `load_world`."""

    seed: int | None = None
    platform: Platform = Platform()
    sensor: SensorModel = SensorModel()
    emitter: EmitterModel = EmitterModel()
    amplitude: tuple[AmplitudeModel, ...] = field(default_factory=_published_amplitude)
    noise: Noise = Noise()
    adc: Adc = Adc()
    ir: Ir = Ir()
    droplet: DropletFirmware = DropletFirmware()
    units: Units = Units()
    gantry: GantryMount = GantryMount()
    faults: Faults = Faults()

    # -- construction ------------------------------------------------------

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "World":
        """Validate a nested mapping (the TOML document) into a World."""
        return _parse_world(d)

    def to_dict(self) -> dict[str, Any]:
        """The full nested mapping (every key) that `from_dict` turns back into self."""
        return _world_to_dict(self)

    def with_overrides(self, overrides: Mapping[str, Any] | None = None, /, **sections: Any) -> "World":
        """A copy with some keys changed, re-validated.

        `overrides` is a nested mapping and/or dotted paths
        (``{"noise.sigma": 0, "faults.droplet.serial_drop": 0.1}``); keyword
        arguments are sections (``with_overrides(noise={"sigma": 0})``).
        ``amplitude`` given as a whole replaces all tables; ``amplitude.255.a``
        changes one value.
        """
        base = self.to_dict()
        merged: dict[str, Any] = {}
        for src in (overrides or {}, sections):
            for key, value in src.items():
                _set_path(merged, key.split("."), value)
        return World.from_dict(_deep_merge(base, merged))

    # -- lookups -------------------------------------------------------------

    @property
    def powers(self) -> tuple[int, ...]:
        """The tabulated power bytes, ascending."""
        return tuple(m.power for m in self.amplitude)

    def amplitude_model(self, power: int) -> AmplitudeModel:
        """The amplitude table for `power`; `UntabulatedPowerError` if none.

        Only tabulated powers are allowed (no interpolation): see docs/world.md.
        """
        for m in self.amplitude:
            if m.power == power:
                return m
        raise UntabulatedPowerError(
            f"no amplitude table for power {power} (tabulated: {', '.join(map(str, self.powers))})"
        )


# --------------------------------------------------------------------------
# parsing and validation


def _fmt(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return str(v)


class _Section:
    """Reads one TOML table, checking keys and types, naming them in errors."""

    def __init__(self, name: str, data: Any, allowed: tuple[str, ...]):
        self.name = name
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise WorldError(f"[{name}]: must be a table, got {_fmt(data)}")
        unknown = [k for k in data if k not in allowed]
        if unknown:
            raise WorldError(f"[{name}] {unknown[0]}: unknown key (allowed: {', '.join(allowed)})")
        self.data = data

    def err(self, key: str, msg: str) -> WorldError:
        return WorldError(f"[{self.name}] {key}: {msg}")

    def number(self, key: str, default: float, *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, hi_open: bool = False) -> float:
        v = self.data.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(key, f"must be a number, got {_fmt(v)}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(key, f"must be finite, got {_fmt(v)}")
        _check_range(self, key, v, lo, hi, lo_open, hi_open)
        return v

    def integer(self, key: str, default: int | None, *, lo: int | None = None, hi: int | None = None,
                optional: bool = False) -> int | None:
        v = self.data.get(key, default)
        if v is None and optional:
            return None
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"must be an integer, got {_fmt(v)}")
        _check_range(self, key, v, lo, hi, False, False)
        return v

    def string(self, key: str, default: str, choices: tuple[str, ...]) -> str:
        v = self.data.get(key, default)
        if not isinstance(v, str):
            raise self.err(key, f"must be a string, got {_fmt(v)}")
        if v not in choices:
            raise self.err(key, f"must be one of {', '.join(repr(c) for c in choices)}, got {v!r}")
        return v

    def per_unit(self, key: str, default: float, n: int, *, lo: float | None = None,
                 hi: float | None = None) -> tuple[float, ...]:
        """A number (same for all n units) or a list of exactly n numbers."""
        v = self.data.get(key, default)
        if isinstance(v, (list, tuple)):
            if len(v) != n:
                raise self.err(key, f"must be a number or a list of n = {n} numbers, got {len(v)}")
            out = []
            for idx, x in enumerate(v):
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise self.err(key, f"element {idx} must be a finite number, got {_fmt(x)}")
                _check_range(self, f"{key}[{idx}]", float(x), lo, hi, False, False)
                out.append(float(x))
            return tuple(out)
        x = self.number(key, default, lo=lo, hi=hi)
        return (x,) * n


def _check_range(sec: _Section, key: str, v: float, lo, hi, lo_open: bool, hi_open: bool) -> None:
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise sec.err(key, f"must be {'>' if lo_open else '>='} {_fmt(lo)}, got {_fmt(v)}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise sec.err(key, f"must be {'<' if hi_open else '<='} {_fmt(hi)}, got {_fmt(v)}")


_TOP_KEYS = ("seed", "platform", "sensor", "emitter", "amplitude", "noise", "adc", "ir",
             "droplet", "units", "gantry", "faults")
_SERIAL_FAULT_KEYS = ("serial_drop", "serial_corrupt", "reply_delay_prob", "reply_delay_s",
                      "reply_loss", "port_vanish", "port_return_s")
_GANTRY_FAULT_KEYS = _SERIAL_FAULT_KEYS + ("missed_steps", "missed_steps_mm", "limit_hit")


def _parse_world(d: Mapping[str, Any]) -> World:
    if not isinstance(d, Mapping):
        raise WorldError(f"world: must be a table, got {_fmt(d)}")
    for k in d:
        if k not in _TOP_KEYS:
            raise WorldError(f"{k}: unknown top-level key (allowed: {', '.join(_TOP_KEYS)})")
    top = _Section("world", {"seed": d["seed"]} if "seed" in d else {}, ("seed",))
    seed = top.integer("seed", None, lo=0, optional=True)
    platform = _parse_platform(d.get("platform"))
    return World(
        seed=seed,
        platform=platform,
        sensor=_parse_sensor(d.get("sensor")),
        emitter=_parse_emitter(d.get("emitter")),
        amplitude=_parse_amplitude(d.get("amplitude")),
        noise=_parse_noise(d.get("noise")),
        adc=_parse_adc(d.get("adc")),
        ir=_parse_ir(d.get("ir")),
        droplet=_parse_droplet(d.get("droplet")),
        units=_parse_units(d.get("units"), platform.n),
        gantry=_parse_gantry(d.get("gantry")),
        faults=_parse_faults(d.get("faults")),
    )


def _parse_platform(data: Any) -> Platform:
    s = _Section("platform", data, ("n", "sensor_radius_cm", "angles_deg", "body_diameter_cm"))
    n = s.integer("n", 6, lo=3, hi=64)
    rho = s.number("sensor_radius_cm", 2.0, lo=0.0, lo_open=True)
    body = s.number("body_diameter_cm", 4.4, lo=0.0, lo_open=True)
    if body < 2 * rho:
        raise s.err("body_diameter_cm", f"must be >= 2 * sensor_radius_cm = {_fmt(2 * rho)}, got {_fmt(body)}")
    if "angles_deg" in s.data:
        raw = s.data["angles_deg"]
        if not isinstance(raw, (list, tuple)):
            raise s.err("angles_deg", f"must be a list of n = {n} numbers, got {_fmt(raw)}")
        if len(raw) != n:
            raise s.err("angles_deg", f"must have n = {n} entries, got {len(raw)}")
        angles = []
        for idx, x in enumerate(raw):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise s.err("angles_deg", f"element {idx} must be a finite number, got {_fmt(x)}")
            angles.append(float(x))
        wrapped = sorted(((a + 180.0) % 360.0) - 180.0 for a in angles)
        if any(abs(b - a) < 1e-9 for a, b in zip(wrapped, wrapped[1:])):
            raise s.err("angles_deg", "two sensors share a direction")
        angles_t = tuple(angles)
    elif n == 6:
        angles_t = Platform().angles_deg
    else:
        # n evenly spaced, numbered clockwise from -180/n deg like the Droplet's basis
        angles_t = tuple(((-180.0 / n - 360.0 * k / n + 180.0) % 360.0) - 180.0 for k in range(n))
    return Platform(n=n, sensor_radius_cm=rho, angles_deg=angles_t, body_diameter_cm=body)


def _parse_sensor(data: Any) -> SensorModel:
    s = _Section("sensor", data, ("c0", "c4", "k"))
    c0 = s.number("c0", 1.0, lo=0.0, lo_open=True)
    c4 = s.number("c4", 1.0)
    k = s.number("k", 0.125, lo=0.0, lo_open=True)
    b = sensor_breakpoint(c0, c4, k)
    if b is None:
        raise s.err("k", f"the branches c0 - c4 a^4 and k / a^4 never meet (no breakpoint) "
                         f"for c0 = {_fmt(c0)}, c4 = {_fmt(c4)}, k = {_fmt(k)}")
    a = np.linspace(0.0, b, 257)
    if np.any(c0 - c4 * a ** 4 <= 0):
        raise s.err("c4", f"the inner branch c0 - c4 a^4 reaches 0 before the breakpoint {b:.4f}")
    return SensorModel(c0=c0, c4=c4, k=k)


def _parse_emitter(data: Any) -> EmitterModel:
    s = _Section("emitter", data, ("c0", "c2", "c4", "k"))
    c0 = s.number("c0", 0.9375, lo=0.0, lo_open=True)
    c2 = s.number("c2", 0.5)
    c4 = s.number("c4", 1.0)
    k = s.number("k", 0.25, lo=0.0, lo_open=True)
    b = emitter_breakpoint(c0, c2, c4, k)
    if b is None:
        raise s.err("k", f"the branches c0 + c2 b^2 - c4 b^4 and k / b^4 never meet (no breakpoint) "
                         f"for c0 = {_fmt(c0)}, c2 = {_fmt(c2)}, c4 = {_fmt(c4)}, k = {_fmt(k)}")
    x = np.linspace(0.0, b, 257)
    if np.any(c0 + c2 * x ** 2 - c4 * x ** 4 <= 0):
        raise s.err("c4", f"the inner branch c0 + c2 b^2 - c4 b^4 reaches 0 before the breakpoint {b:.4f}")
    return EmitterModel(c0=c0, c2=c2, c4=c4, k=k)


def _parse_amplitude(data: Any) -> tuple[AmplitudeModel, ...]:
    if data is None:
        return _published_amplitude()
    if not isinstance(data, Mapping):
        raise WorldError(f"[amplitude]: must be a table of [amplitude.<power>] tables, got {_fmt(data)}")
    if not data:
        raise WorldError("[amplitude]: needs at least one [amplitude.<power>] table")
    out = []
    for key, table in data.items():
        name = f"amplitude.{key}"
        try:
            power = int(str(key), 10)
        except ValueError:
            raise WorldError(f"[amplitude] {key}: the table name must be a power byte 0-255") from None
        if not 0 <= power <= 255 or str(key).strip() != str(key):
            raise WorldError(f"[amplitude] {key}: power byte must be 0-255, got {key}")
        s = _Section(name, table, ("a", "r0", "c"))
        if not isinstance(table, Mapping) or not all(k in table for k in ("a", "r0", "c")):
            missing = [k for k in ("a", "r0", "c") if k not in s.data]
            raise s.err(missing[0], "missing (each power table needs a, r0 and c)")
        out.append(AmplitudeModel(
            power=power,
            a=s.number("a", 0.0, lo=0.0, lo_open=True),
            r0=s.number("r0", 0.0),  # any: a pole behind the sensor (r0 < 0) is fine
            c=s.number("c", 0.0),
        ))
    powers = [m.power for m in out]
    if len(set(powers)) != len(powers):
        dup = next(p for p in powers if powers.count(p) > 1)
        raise WorldError(f"[amplitude] {dup}: power given twice")
    return tuple(sorted(out, key=lambda m: m.power))


def _parse_noise(data: Any) -> Noise:
    s = _Section("noise", data, ("model", "sigma"))
    return Noise(model=s.string("model", "firmware", ("firmware", "gaussian")),
                 sigma=s.number("sigma", 1.6, lo=0.0))


def _parse_adc(data: Any) -> Adc:
    s = _Section("adc", data, ("ceiling", "ambient", "offset"))
    offset = s.integer("offset", 72, lo=0, hi=255)
    ceiling = s.integer("ceiling", 199, lo=1, hi=255)
    if ceiling > offset + 127:
        raise s.err("ceiling", f"must be <= offset + 127 = {offset + 127} (8-bit signed ADC), got {ceiling}")
    floor = max(0, offset - 128)
    ambient = s.number("ambient", 20.0, lo=float(floor))
    if ambient >= ceiling:
        raise s.err("ambient", f"must be < ceiling = {ceiling}, got {_fmt(ambient)}")
    return Adc(ceiling=ceiling, ambient=ambient, offset=offset)


def _parse_ir(data: Any) -> Ir:
    s = _Section("ir", data, ("loss", "tx_id", "rx_id"))
    return Ir(loss=s.number("loss", 0.03, lo=0.0, hi=1.0),
              tx_id=s.integer("tx_id", 0x8F6D, lo=0, hi=0xFFFF),
              rx_id=s.integer("rx_id", 0x4A3B, lo=0, hi=0xFFFF))


def _parse_droplet(data: Any) -> DropletFirmware:
    keys = ("firmware", "ir_glitch", "tx_busy", "rx_stuck", "stray_message")
    s = _Section("droplet", data, keys)
    rates = {k: s.number(k, 0.0, lo=0.0, hi=1.0) for k in keys[1:]}
    return DropletFirmware(firmware=s.string("firmware", "264557f", FIRMWARES), **rates)


def _parse_units(data: Any, n: int) -> Units:
    s = _Section("units", data, ("sensor_gain", "emitter_gain", "sensor_skew_deg"))
    return Units(sensor_gain=s.per_unit("sensor_gain", 1.0, n, lo=0.0),
                 emitter_gain=s.per_unit("emitter_gain", 1.0, n, lo=0.0),
                 sensor_skew_deg=s.per_unit("sensor_skew_deg", 0.0, n, lo=-45.0, hi=45.0))


def _parse_gantry(data: Any) -> GantryMount:
    s = _Section("gantry", data, ("r_at_home_cm", "rx_zero_deg", "tx_zero_deg",
                                  "encoder_resolution_mm", "settings", "grbl_build"))
    raw = s.data.get("settings", {})
    if not isinstance(raw, Mapping):
        raise s.err("settings", f"must be a table of $n overrides (\"130\" = 265.0), got {_fmt(raw)}")
    settings = []
    for key, value in raw.items():
        if not (isinstance(key, str) and key.isdigit() and key.isascii()):
            raise WorldError(f"[gantry.settings] {key}: key must be a GRBL setting number such as \"130\"")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise WorldError(f"[gantry.settings] {key}: must be a number, got {_fmt(value)}")
        settings.append((int(key), float(value)))
    return GantryMount(
        r_at_home_cm=s.number("r_at_home_cm", 31.0, lo=0.0, lo_open=True),
        rx_zero_deg=s.number("rx_zero_deg", -360.0),
        tx_zero_deg=s.number("tx_zero_deg", -360.0),
        encoder_resolution_mm=s.number("encoder_resolution_mm", 0.5, lo=0.0, lo_open=True),
        settings=tuple(sorted(settings)),
        grbl_build=s.string("grbl_build", "stock", ("stock", "force_set_origin")),
    )


def _parse_device_faults(name: str, data: Any, keys: tuple[str, ...]) -> dict[str, float]:
    s = _Section(name, data, keys)
    out = {}
    for key in keys:
        default = getattr(GantryFaults(), key)
        if key in ("reply_delay_s", "missed_steps_mm"):
            out[key] = s.number(key, default, lo=0.0)
        elif key == "port_return_s":
            out[key] = s.number(key, default)
        else:
            out[key] = s.number(key, default, lo=0.0, hi=1.0)
    return out


def _parse_faults(data: Any) -> Faults:
    s = _Section("faults", data, ("droplet", "gantry"))
    return Faults(
        droplet=DeviceFaults(**_parse_device_faults("faults.droplet", s.data.get("droplet"), _SERIAL_FAULT_KEYS)),
        gantry=GantryFaults(**_parse_device_faults("faults.gantry", s.data.get("gantry"), _GANTRY_FAULT_KEYS)),
    )


# --------------------------------------------------------------------------
# back to a mapping, merging


def _plain(obj: Any) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(obj):
        if not f.init:
            continue
        v = getattr(obj, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def _world_to_dict(w: World) -> dict[str, Any]:
    d: dict[str, Any] = {}
    if w.seed is not None:
        d["seed"] = w.seed
    d["platform"] = _plain(w.platform)
    d["sensor"] = _plain(w.sensor)
    d["emitter"] = _plain(w.emitter)
    d["amplitude"] = {str(m.power): {"a": m.a, "r0": m.r0, "c": m.c} for m in w.amplitude}
    d["noise"] = _plain(w.noise)
    d["adc"] = _plain(w.adc)
    d["ir"] = _plain(w.ir)
    d["droplet"] = _plain(w.droplet)
    d["units"] = _plain(w.units)
    g = _plain(w.gantry)
    g["settings"] = {str(k): v for k, v in w.gantry.settings}
    d["gantry"] = g
    d["faults"] = {"droplet": _plain(w.faults.droplet), "gantry": _plain(w.faults.gantry)}
    return d


def _set_path(d: dict[str, Any], path: list[str], value: Any) -> None:
    for p in path[:-1]:
        nxt = d.setdefault(p, {})
        if not isinstance(nxt, dict):
            nxt = d[p] = {}
        d = nxt
    d[path[-1]] = value


def _deep_merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if k == "amplitude" and isinstance(v, Mapping) and not all(
                isinstance(t, Mapping) and set(t) < {"a", "r0", "c"} for t in v.values()):
            # complete tables given: they replace the world's tables
            out[k] = copy.deepcopy(dict(v))
        elif isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


# --------------------------------------------------------------------------
# files


def default_world_path() -> Path:
    """The shipped default world, ``droplet_data/worlds/droplet-2013.toml``.

    Falls back to the repository's ``data/worlds`` folder when the project is
    used from a checkout without being installed.
    """
    try:
        res = resources.files("droplet_data") / "worlds" / DEFAULT_WORLD_NAME
        if res.is_file():
            return Path(str(res))
    except (ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parent.parent / "data" / "worlds" / DEFAULT_WORLD_NAME


def load_world(path: str | Path | None = None) -> World:
    """Load and validate a world profile (TOML); None = the shipped default world."""
    p = default_world_path() if path is None else Path(path)
    try:
        text = p.read_bytes()
    except OSError as e:
        raise WorldError(f"{p}: cannot read world profile ({e.strerror or e})") from None
    try:
        doc = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise WorldError(f"{p}: not valid TOML ({e})") from None
    return World.from_dict(doc)
