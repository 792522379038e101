"""Compile-time options of the emulated GRBL 1.1h build (GRBL's ``config.h``).

`Build` holds the options a world may change (``[gantry] build``); every other
option is stock, listed here as constants with the name config.h gives it.
Stock gnea/grbl 1.1h: VARIABLE_SPINDLE, HOMING_INIT_LOCK, REPORT_FIELD_* all
on, CHECK_LIMITS_AT_INIT, FORCE_BUFFER_SYNC_DURING_{EEPROM_WRITE,WCO_CHANGE},
ENABLE_RESTORE_EEPROM_*, ENABLE_BUILD_INFO_WRITE_COMMAND; no ENABLE_M7, no
USE_LINE_NUMBERS, no PARKING_ENABLE, no ENABLE_SAFETY_DOOR_INPUT_PIN, no
HOMING_FORCE_SET_ORIGIN, no MAX_STEP_RATE_HZ. So ``$I`` prints ``[OPT:V,15,128]``.
"""

from __future__ import annotations

from dataclasses import dataclass

GRBL_VERSION = "1.1h"
GRBL_VERSION_BUILD = "20190830"

N_AXIS = 3
AXES = "XYZ"
RX_BUFFER_SIZE = 128          # serial.h: bytes the host may have in flight (Bf: second number)
BLOCK_BUFFER_SIZE = 16        # planner.h: one block is kept free, so 15 usable
LINE_BUFFER_SIZE = 80         # protocol.h: 79 characters after filtering, plus the NUL
N_STARTUP_LINE = 2
N_COORDINATE_SYSTEM = 6       # G54-G59
MAX_LINE_NUMBER = 10_000_000  # gcode.c
MAX_TOOL_NUMBER = 255
MM_PER_INCH = 25.4

# overrides (config.h), percent
DEFAULT_FEED_OVERRIDE = 100
MAX_FEED_RATE_OVERRIDE = 200
MIN_FEED_RATE_OVERRIDE = 10
FEED_OVERRIDE_COARSE_INCREMENT = 10
FEED_OVERRIDE_FINE_INCREMENT = 1
DEFAULT_RAPID_OVERRIDE = 100
RAPID_OVERRIDE_MEDIUM = 50
RAPID_OVERRIDE_LOW = 25
DEFAULT_SPINDLE_SPEED_OVERRIDE = 100
MAX_SPINDLE_SPEED_OVERRIDE = 200
MIN_SPINDLE_SPEED_OVERRIDE = 10
SPINDLE_OVERRIDE_COARSE_INCREMENT = 10
SPINDLE_OVERRIDE_FINE_INCREMENT = 1

# status report refresh (config.h): reports between WCO / Ov fields
REPORT_OVR_REFRESH_BUSY_COUNT = 20
REPORT_OVR_REFRESH_IDLE_COUNT = 10
REPORT_WCO_REFRESH_BUSY_COUNT = 30
REPORT_WCO_REFRESH_IDLE_COUNT = 10

SAFETY_DOOR_SPINDLE_DELAY_S = 4.0   # restoring the spindle after the door closes
SAFETY_DOOR_COOLANT_DELAY_S = 1.0
HOMING_AXIS_SEARCH_SCALAR = 1.5     # limits.c: the search covers 1.5 x max travel


@dataclass(frozen=True)
class Build:
    """The config.h options a world may set (all off: the stock build).

    homing_force_set_origin: HOMING_FORCE_SET_ORIGIN, machine zero at the
    pulled-off home position (``[OPT:]`` shows ``Z``); stock sets the position
    to minus the pull-off ($27) instead. max_step_rate_hz: MAX_STEP_RATE_HZ,
    when defined ``$100-$112`` writes above it answer ``error:12``.
    """

    homing_force_set_origin: bool = False
    max_step_rate_hz: int | None = None

    def option_codes(self) -> str:
        """The letters of ``[OPT:...]`` (report.c order)."""
        return "V" + ("Z" if self.homing_force_set_origin else "")
