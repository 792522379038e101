"""GRBL's settings (``settings.h``'s ``settings_t``): named fields, the ``$n`` table, defaults.

Units as ``$$`` shows them: steps/unit, units/min, units/s^2 (GRBL keeps
acceleration in units/min^2 internally), travel in units and positive (GRBL
stores it negated). On this rig Y and Z are turntables, so their "mm" are deg.
"""

from __future__ import annotations

from .config import N_AXIS, Build
from .report import Status, fmt_float

#: The rig's firmware defaults ($n -> value): ``defaults.h`` as this rig was built.
#: A world overrides them (``[gantry] settings``); ``$RST=$`` goes back to those values.
DEFAULTS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1,
    11: 0.010, 12: 0.002, 13: 0,
    20: 1, 21: 1, 22: 1, 23: 0,
    24: 100.0, 25: 1000.0, 26: 250, 27: 1.0,
    30: 1000, 31: 0, 32: 0,
    100: 80.0, 101: 400.0 / 360.0, 102: 400.0 / 360.0,
    110: 600.0, 111: 3600.0, 112: 3600.0,
    120: 50.0, 121: 180.0, 122: 180.0,
    130: 265.0, 131: 720.0, 132: 720.0,
}

# $n -> field name; int fields are truncated (uint8), flag fields become 0/1
_SCALAR = {
    0: "pulse_microseconds", 1: "stepper_idle_lock_time", 2: "step_invert_mask",
    3: "dir_invert_mask", 4: "invert_st_enable", 5: "invert_limit_pins", 6: "invert_probe_pin",
    10: "status_report_mask", 11: "junction_deviation", 12: "arc_tolerance",
    13: "report_inches", 20: "soft_limit_enable", 21: "hard_limit_enable",
    22: "homing_enable", 23: "homing_dir_mask", 24: "homing_feed_rate", 25: "homing_seek_rate",
    26: "homing_debounce_delay", 27: "homing_pulloff", 30: "rpm_max", 31: "rpm_min",
    32: "laser_mode",
}
_AXIS = {100: "steps_per_mm", 110: "max_rate", 120: "acceleration", 130: "max_travel"}
_UINT8 = {0, 1, 2, 3, 10, 23, 26}
_FLAGS = {4, 5, 6, 13, 20, 21, 22, 32}
_RPM = {30, 31}
NUMBERS = tuple(sorted(DEFAULTS))


class Settings:
    """GRBL's settings as named fields (see the module docstring); ``s[n]`` reads ``$n``."""

    __slots__ = tuple(_SCALAR.values()) + tuple(_AXIS.values())

    def __init__(self, values: dict[int, float] | None = None):
        for n, name in _SCALAR.items():
            setattr(self, name, 0)
        for name in _AXIS.values():
            setattr(self, name, [0.0] * N_AXIS)
        for n, v in (values or DEFAULTS).items():
            self._set(n, v)

    def copy(self) -> "Settings":
        return Settings(self.as_map())

    def as_map(self) -> dict[int, float]:
        """{$n: value} for every setting."""
        return {n: self[n] for n in NUMBERS}

    def __getitem__(self, n: int) -> float:
        base = n - n % 10
        if base in _AXIS and n % 10 < N_AXIS:
            return getattr(self, _AXIS[base])[n % 10]
        if n in _SCALAR:
            return float(getattr(self, _SCALAR[n]))
        raise KeyError(n)

    def _set(self, n: int, value: float) -> None:
        base = n - n % 10
        if base in _AXIS and n % 10 < N_AXIS:
            getattr(self, _AXIS[base])[n % 10] = float(value)
        elif n in _FLAGS:
            setattr(self, _SCALAR[n], bool(int(value)))
        elif n in _UINT8:
            setattr(self, _SCALAR[n], int(value) & 0xFF)
        else:
            setattr(self, _SCALAR[n], float(value))

    def store(self, n: int, value: float, build: Build) -> Status:
        """``$n=value`` as settings_store_global_setting checks it; the status to answer.

        One departure from stock (docs/protocol.md): $100-$122 = 0 is refused with
        error:3, since it would leave the axis undefined (stock stores it and divides by zero).
        """
        if value < 0.0:
            return Status.NEGATIVE_VALUE
        if n >= 100:
            base, axis = n - n % 10, n % 10
            if base not in _AXIS or axis >= N_AXIS:
                return Status.INVALID_STATEMENT
            if base in (100, 110, 120) and value == 0.0:
                return Status.INVALID_STATEMENT
            if build.max_step_rate_hz is not None and base in (100, 110):
                spu = value if base == 100 else self.steps_per_mm[axis]
                rate = value if base == 110 else self.max_rate[axis]
                if spu * rate > build.max_step_rate_hz * 60.0:
                    return Status.MAX_STEP_RATE_EXCEEDED
            self._set(n, value)
            return Status.OK
        if n not in _SCALAR:
            return Status.INVALID_STATEMENT
        if n == 0 and int(value) < 3:
            return Status.SETTING_STEP_PULSE_MIN
        if n == 20 and int(value) and not self.homing_enable:
            return Status.SOFT_LIMIT_ERROR
        self._set(n, value)
        if n == 22 and not self.homing_enable:
            self.soft_limit_enable = False          # soft limits need homing
        return Status.OK

    def dump(self) -> list[str]:
        """The ``$$`` lines (report_grbl_settings)."""
        out = []
        for n in NUMBERS:
            v = self[n]
            if n in _UINT8 or n in _FLAGS:
                out.append(f"${n}={int(v)}")
            elif n in _RPM:
                out.append(f"${n}={fmt_float(v, 0)}")
            else:
                out.append(f"${n}={fmt_float(v, 3)}")
        return out
