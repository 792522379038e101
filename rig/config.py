"""Rig configuration: ports, mount offsets, tolerances, timeouts (a strict TOML file).

Every key has a default, so an empty file (or no file) is a valid configuration
for the emulated rig. Unknown keys and wrong types are an InputError naming the
key, e.g. ``[timeouts] line_s: expected a number, got 'x'``.

Times are wall-clock seconds, lengths mm or cm as the key's name says.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from analysis.errors import InputError
from rig.tomlfile import load_toml

#: Planning assumptions for when no gantry is connected (dry runs, estimates before a
#: run): the rig as docs/architecture.md describes it ($100-$102 steps per unit,
#: $130-$132 travel, a 10 mm/s linear actuator and 10 rpm steppers: $110-$112 per
#: minute, $120-$122 per second squared). A run never uses them: it reads every
#: setting it needs from the controller (`$$`) and stores those in start.json.
PLANNING_SETTINGS: dict[int, float] = {
    100: 80.0, 101: 400.0 / 360.0, 102: 400.0 / 360.0,
    110: 600.0, 111: 3600.0, 112: 3600.0,
    120: 50.0, 121: 180.0, 122: 180.0,
    130: 265.0, 131: 720.0, 132: 720.0,
}


@dataclass(frozen=True)
class Ports:
    """Serial ports (device path or pyserial URL); empty = not configured."""

    gantry: str = ""
    droplet: str = ""


@dataclass(frozen=True)
class Mount:
    """Where the rig's machine zero sits in (R, a_rx, a_tx): architecture.md kinematics."""

    r_at_home_cm: float = 31.0
    rx_zero_deg: float = -360.0
    tx_zero_deg: float = -360.0


@dataclass(frozen=True)
class GantryConfig:
    """Encoder tolerance (mm) and the GRBL settings: the planning assumptions until a
    run replaces them with the controller's `$$` (`RigConfig.with_settings`)."""

    encoder_tolerance_mm: float = 1.0
    settings: dict[int, float] = field(default_factory=lambda: dict(PLANNING_SETTINGS))


@dataclass(frozen=True)
class Timeouts:
    """Wall-clock limits (s) on every wait."""

    line_s: float = 1.0          # one GRBL command / console reply
    home_s: float = 180.0        # `$H` until `ok`
    move_margin_s: float = 10.0  # added to the estimated move time
    reset_s: float = 5.0         # soft reset until the banner
    measure_s: float = 10.0      # one matrix line (264557f gives up 7.2 s after rnb_c)
    reconnect_s: float = 30.0    # total backoff when a port vanished
    poll_s: float = 0.02         # status polling interval while moving


@dataclass(frozen=True)
class Measure:
    """Retry policy and the failure/spurious tests for a matrix."""

    attempts: int = 5             # host attempts per (point, repeat), line noise aside
    # attempts lost to line noise (a damaged line or echo) allowed a repeat on top: as many as
    # the session's observed noise rate needs for a 1e-3 chance of failing, at most this many
    max_noisy_attempts: int = 100
    background: int = 7           # largest entry below this = request not heard
    spurious_bearing_deg: float = 90.0  # row-sum bearing this far from the rig's theta
    tx_id: int | None = None      # expected TX id (None: accept any)
    batch: bool = True            # use `rnb_n` when the firmware knows it
    checksum: bool = True         # ask for `rnb_ck 1` when the firmware knows it
    max_batch: int = 50           # longest `rnb_n` batch


@dataclass(frozen=True)
class Run:
    """Part flushing: every `flush_rows` rows or `flush_s` seconds."""

    # on hardware flush_s comes first (about 19 matrices in 10 s); in virtual time flush_rows
    # does, and each part costs ~10-20 ms (parquet + fsync): docs/performance.md
    flush_rows: int = 1000
    flush_s: float = 10.0
    max_recoveries: int = 5       # re-homes / reconnects for one point before giving up on it
    max_points_given_up: int = 3  # points given up in a row before the run stops


@dataclass(frozen=True)
class RigConfig:
    """The whole rig configuration."""

    ports: Ports = field(default_factory=Ports)
    mount: Mount = field(default_factory=Mount)
    gantry: GantryConfig = field(default_factory=GantryConfig)
    timeouts: Timeouts = field(default_factory=Timeouts)
    measure: Measure = field(default_factory=Measure)
    run: Run = field(default_factory=Run)

    def snapshot(self) -> dict[str, Any]:
        """A JSON-ready dict (settings keys as strings), as stored in start.json."""
        d = dataclasses.asdict(self)
        d["gantry"]["settings"] = {str(k): v for k, v in self.gantry.settings.items()}
        return d

    def with_settings(self, settings: dict[int, float]) -> "RigConfig":
        """This configuration with the controller's `$$` in place of the assumed settings
        (nothing of the assumptions is kept: a setting `$$` lacks stays missing)."""
        return dataclasses.replace(self, gantry=dataclasses.replace(self.gantry, settings=dict(settings)))


_SECTIONS = {
    "ports": Ports, "mount": Mount, "gantry": GantryConfig,
    "timeouts": Timeouts, "measure": Measure, "run": Run,
}


def _check_value(section: str, name: str, ftype: Any, value: Any) -> Any:
    where = f"[{section}] {name}"
    t = ftype if isinstance(ftype, str) else getattr(ftype, "__name__", str(ftype))
    if t in ("float",):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{where}: expected a number, got {value!r}")
        if value < 0 and section != "mount":
            raise InputError(f"{where}: must be >= 0, got {value!r}")
        return float(value)
    if t == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        if value < 1:
            raise InputError(f"{where}: must be >= 1, got {value!r}")
        return value
    if t == "int | None":
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise InputError(f"{where}: expected a non-negative integer, got {value!r}")
        return value
    if t == "bool":
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true or false, got {value!r}")
        return value
    if t == "str":
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    if t == "dict[int, float]":
        if not isinstance(value, dict):
            raise InputError(f"{where}: expected a table of $n = value, got {value!r}")
        out = dict(PLANNING_SETTINGS)
        for k, v in value.items():
            key = k[1:] if k.startswith("$") else k
            if not key.isdigit():
                raise InputError(f"{where}: {k!r}: expected a GRBL setting number such as \"130\"")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{where}.{k}: expected a number, got {v!r}")
            out[int(key)] = float(v)
        return out
    raise AssertionError(f"unhandled config type {t}")  # a new field without a checker


def config_from_dict(data: dict[str, Any]) -> RigConfig:
    """Build a RigConfig from parsed TOML, strictly (InputError naming the key)."""
    sections: dict[str, Any] = {}
    for sec, value in data.items():
        if sec not in _SECTIONS:
            raise InputError(f"[{sec}]: unknown section (known: {', '.join(_SECTIONS)})")
        if not isinstance(value, dict):
            raise InputError(f"[{sec}]: expected a table, got {value!r}")
        cls = _SECTIONS[sec]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, v in value.items():
            if name not in fields:
                raise InputError(f"[{sec}] {name}: unknown key (known: {', '.join(fields)})")
            kwargs[name] = _check_value(sec, name, fields[name].type, v)
        sections[sec] = cls(**kwargs)
    return RigConfig(**sections)


def load_config(path: str | Path | None = None) -> RigConfig:
    """Read a rig configuration TOML file; None gives the defaults."""
    if path is None:
        return RigConfig()
    return load_toml(path, "configuration file", config_from_dict)


def config_from_snapshot(snap: dict[str, Any]) -> RigConfig:
    """Rebuild the RigConfig stored in a run's start.json."""
    data = {k: dict(v) for k, v in snap.items()}
    if "gantry" in data and "settings" in data["gantry"]:
        data["gantry"]["settings"] = {str(k): v for k, v in data["gantry"]["settings"].items()}
    if "measure" in data and data["measure"].get("tx_id") is None:
        data["measure"].pop("tx_id", None)
    return config_from_dict(data)
