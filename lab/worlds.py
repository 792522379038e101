"""Derived emulated worlds and their truth: a shipped world with dotted-key overrides written
as a new TOML file, the analysis ModelSet of a world's constants, and fresh readings of a
world's own noise pipeline (what studies and benchmarks compare fits and estimators against).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import tomllib

import numpy as np

from analysis.curves import AmplitudeCurve, AngularCurve
from analysis.errors import InputError
from analysis.models import (FirmwareStatistic, Gaussian, ModelSet, OffsetInverseSquare,
                             PaperEmitter, PaperSensor)
from analysis.platform import Platform
from firmware_sim.curves import AmplitudeTable, EmitterTable, SensorTable


def base_world_text(base: str, relative_to: Path | None = None) -> str:
    """The text of a world: a file name in droplet_data/worlds, or a path (relative to
    ``relative_to`` when given and not absolute)."""
    shipped = resources.files("droplet_data") / "worlds" / base
    if "/" not in base and shipped.is_file():
        return shipped.read_text()
    p = Path(base)
    if not p.is_absolute() and relative_to is not None:
        p = relative_to / p
    if not p.is_file():
        raise InputError(f"world {base!r}: neither a shipped world nor a file")
    return p.read_text()


def apply_overrides(doc: dict, overrides: dict[str, Any]) -> dict:
    """``doc`` with each dotted key set (``noise.sigma``, ``amplitude.255.a``); a table value
    (a dict) is merged into the table the key names."""
    for key, value in overrides.items():
        parts = key.split(".")
        node = doc
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise InputError(f"override {key!r}: {part!r} is a value, not a table")
            node = nxt
        if isinstance(value, dict) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]].update(value)
        else:
            node[parts[-1]] = value
    return doc


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(float(v))
    return str(int(v)) if isinstance(v, (int, np.integer)) else repr(v)


def to_toml(doc: dict) -> str:
    """A TOML document of nested tables of numbers, strings, booleans and lists."""
    lines: list[str] = []

    def emit(prefix: str, d: dict) -> None:
        plain = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and (plain or not tables):
            lines.append(f"[{prefix}]")
        for k, v in plain.items():
            lines.append(f"{k} = {_value(v)}")
        for k, v in tables.items():
            emit(f"{prefix}.{k}" if prefix else str(k), v)
    emit("", doc)
    return "\n".join(lines) + "\n"


def derived_world_text(base: str, overrides: dict[str, Any], relative_to: Path | None = None) -> str:
    """The base world with ``overrides`` applied, as TOML text (validated by loading it)."""
    from firmware_sim.world import World, WorldError

    doc = apply_overrides(tomllib.loads(base_world_text(base, relative_to)), dict(overrides))
    text = to_toml(doc)
    try:
        World.from_dict(tomllib.loads(text))
    except WorldError as exc:
        raise InputError(f"world {base!r} with {overrides}: {exc}") from None
    return text


def _truth_curves(world):
    """(S, E, {power: A_p}) of a world as analysis models: its families' constants, or its
    tables as ``analysis.curves`` (the same PCHIP through the same points; only the end slopes
    differ, flat at 0 and 180 deg and the 1/r^2 tail's at the last r, inside the first and
    last intervals)."""
    s, e = world.sensor, world.emitter
    S = AngularCurve(s.angle_deg, s.value_at) if isinstance(s, SensorTable) \
        else PaperSensor(s.c0, s.c4, s.k)
    E = AngularCurve(e.angle_deg, e.value_at) if isinstance(e, EmitterTable) \
        else PaperEmitter(e.c0, e.c2, e.c4, e.k)
    amps = {a.power: AmplitudeCurve(a.r_cm, a.counts) if isinstance(a, AmplitudeTable)
            else OffsetInverseSquare(a.a, a.r0, a.c) for a in world.amplitude}
    return S, E, amps


def world_models(world, observation=None, adc_ceiling=None):
    """The analysis ModelSet of an emulated world's truth: its sensor, emitter and amplitude
    models (``_truth_curves``), platform, per-unit gains and skews, and ``observation``
    (default: the world's own pipeline as an observation model)."""

    p = world.platform
    if observation is None:
        if world.noise.model == "firmware":
            observation = FirmwareStatistic(sigma=world.noise.sigma, ambient=world.adc.ambient,
                                            ceiling=world.adc.ceiling, floor=world.adc.floor)
        else:                       # round(lambda + N(0, sigma)): rounding adds 1/12 count^2
            observation = Gaussian(float(np.sqrt(world.noise.sigma ** 2 + 1 / 12)))
            adc_ceiling = float(np.floor(world.adc.ceiling - world.adc.ambient))
    platform = Platform.from_dict({"n": p.n, "rho_cm": p.sensor_radius_cm,
                                   "angles_deg": list(p.angles_deg),
                                   "body_diameter_cm": p.body_diameter_cm})
    S, E, amps = _truth_curves(world)
    return ModelSet(platform, S, E, amps, noise=observation, adc_ceiling=adc_ceiling,
                    sensor_gain=np.asarray(world.units.sensor_gain, float),
                    emitter_gain=np.asarray(world.units.emitter_gain, float),
                    sensor_offset_rad=world.units.sensor_skew_rad,
                    emitter_offset_rad=world.units.emitter_skew_rad)


def readings(world, R, theta, phi, rng, power=255):
    """Fresh readings (N, n, n) of the world's pipeline at poses (cm, rad), and the truth."""
    from firmware_sim.physics import brightness_matrix
    from firmware_sim.sensing import measure_matrix

    truth = brightness_matrix(world, R, theta, phi, power)
    L = np.stack([measure_matrix(world, rng, truth[k])[0] for k in range(truth.shape[0])])
    return L.astype(float), truth
