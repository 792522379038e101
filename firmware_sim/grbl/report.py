"""What GRBL prints (``report.c``): status and alarm codes, feedback messages, the
status report, ``$G``, ``$#``, ``$I`` and the number formats.

Every function takes the controller ``g`` (firmware_sim.grbl.gantry.Gantry)
and returns text; the caller puts it on the wire.
"""

from __future__ import annotations

from enum import IntEnum

from .config import (GRBL_VERSION, GRBL_VERSION_BUILD, MM_PER_INCH, N_AXIS,
                     REPORT_OVR_REFRESH_BUSY_COUNT, REPORT_OVR_REFRESH_IDLE_COUNT,
                     REPORT_WCO_REFRESH_BUSY_COUNT, REPORT_WCO_REFRESH_IDLE_COUNT)

BANNER = b"\r\nGrbl " + GRBL_VERSION.encode() + b" ['$' for help]\r\n"
HELP = "[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]"


class Status(IntEnum):
    """report.h STATUS_* (the N of ``error:N``; OK prints ``ok``)."""

    OK = 0
    EXPECTED_COMMAND_LETTER = 1
    BAD_NUMBER_FORMAT = 2
    INVALID_STATEMENT = 3
    NEGATIVE_VALUE = 4
    SETTING_DISABLED = 5
    SETTING_STEP_PULSE_MIN = 6
    SETTING_READ_FAIL = 7
    IDLE_ERROR = 8
    SYSTEM_GC_LOCK = 9
    SOFT_LIMIT_ERROR = 10
    OVERFLOW = 11
    MAX_STEP_RATE_EXCEEDED = 12
    CHECK_DOOR = 13
    LINE_LENGTH_EXCEEDED = 14
    TRAVEL_EXCEEDED = 15
    INVALID_JOG_COMMAND = 16
    SETTING_DISABLED_LASER = 17
    GCODE_UNSUPPORTED_COMMAND = 20
    GCODE_MODAL_GROUP_VIOLATION = 21
    GCODE_UNDEFINED_FEED_RATE = 22
    GCODE_COMMAND_VALUE_NOT_INTEGER = 23
    GCODE_AXIS_COMMAND_CONFLICT = 24
    GCODE_WORD_REPEATED = 25
    GCODE_NO_AXIS_WORDS = 26
    GCODE_INVALID_LINE_NUMBER = 27
    GCODE_VALUE_WORD_MISSING = 28
    GCODE_UNSUPPORTED_COORD_SYS = 29
    GCODE_G53_INVALID_MOTION_MODE = 30
    GCODE_AXIS_WORDS_EXIST = 31
    GCODE_NO_AXIS_WORDS_IN_PLANE = 32
    GCODE_INVALID_TARGET = 33
    GCODE_ARC_RADIUS_ERROR = 34
    GCODE_NO_OFFSETS_IN_PLANE = 35
    GCODE_UNUSED_WORDS = 36
    GCODE_G43_DYNAMIC_AXIS_ERROR = 37
    GCODE_MAX_VALUE_EXCEEDED = 38


class Alarm(IntEnum):
    """report.h EXEC_ALARM_* (the N of ``ALARM:N``)."""

    HARD_LIMIT = 1
    SOFT_LIMIT = 2
    ABORT_CYCLE = 3
    PROBE_FAIL_INITIAL = 4
    PROBE_FAIL_CONTACT = 5
    HOMING_FAIL_RESET = 6
    HOMING_FAIL_DOOR = 7
    HOMING_FAIL_PULLOFF = 8
    HOMING_FAIL_APPROACH = 9


#: report_feedback_message texts (printed as ``[MSG:...]``)
MSG_CRITICAL_EVENT = "Reset to continue"
MSG_ALARM_LOCK = "'$H'|'$X' to unlock"
MSG_ALARM_UNLOCK = "Caution: Unlocked"
MSG_ENABLED = "Enabled"
MSG_DISABLED = "Disabled"
MSG_SAFETY_DOOR_AJAR = "Check Door"
MSG_CHECK_LIMITS = "Check Limits"
MSG_PROGRAM_END = "Pgm End"
MSG_RESTORE_DEFAULTS = "Restoring defaults"
MSG_SPINDLE_RESTORE = "Restoring spindle"
MSG_SLEEP_MODE = "Sleeping"


def status_message(code: int) -> str:
    """``ok`` or ``error:N``."""
    return "ok" if code == 0 else f"error:{int(code)}"


def fmt_float(x: float, nd: int) -> str:
    """printFloat: ``nd`` decimals, never ``-0.000``."""
    s = f"{x:.{nd}f}"
    return s[1:] if s[0] == "-" and not s.strip("-0.") else s


def axis_values(g, v) -> str:
    """report_util_axis_values: mm with 3 decimals, or inches with 4 when $13 = 1."""
    if g.settings.report_inches:
        return ",".join(fmt_float(x / MM_PER_INCH, 4) for x in v)
    s = ",".join([f"{x:.3f}" for x in v])
    return s if "-0.000" not in s else ",".join(fmt_float(x, 3) for x in v)


def rate_value(g, r: float) -> str:
    """printFloat_RateValue: mm/min with 0 decimals, or in/min with 1 when $13 = 1."""
    return fmt_float(r / MM_PER_INCH, 1) if g.settings.report_inches else fmt_float(r, 0)


# -- the status report -------------------------------------------------------------------
def realtime_status(g) -> str:
    """report_realtime_status: ``<State|MPos:...|Bf:..|FS:..|Pn:..|WCO:..|Ov:..|A:..|Enc:..>``.

    ``Enc`` is this rig's extension (the X encoder, mm), always last."""
    s = g.settings
    mpos = g.mpos()
    parts = [g.state_name()]
    # phase 1: position, machine or work (WCO is computed only when printed or needed)
    wco = None
    if not (s.status_report_mask & 1) or g.report_wco_counter == 0:
        wco = g.gc.work_offset()
    if s.status_report_mask & 1:
        parts.append("MPos:" + axis_values(g, mpos))
    else:
        parts.append("WPos:" + axis_values(g, [mpos[i] - wco[i] for i in range(N_AXIS)]))
    # phase 2: buffers, feed and speed, pins
    if s.status_report_mask & 2:
        parts.append(f"Bf:{g.planner.available()},{g.rx_available()}")
    parts.append(f"FS:{rate_value(g, g.realtime_rate())},{fmt_float(g.spindle_speed_now(), 0)}")
    actual = g.actual_position()
    pins = g.axes.pressed(actual)
    if pins:
        parts.append("Pn:" + pins)
    # phase 3: work offset and overrides, refreshed every so many reports
    busy = g.state_busy()
    if g.report_wco_counter > 0:
        g.report_wco_counter -= 1
    else:
        g.report_wco_counter = (REPORT_WCO_REFRESH_BUSY_COUNT if busy else REPORT_WCO_REFRESH_IDLE_COUNT) - 1
        if g.report_ovr_counter == 0:
            g.report_ovr_counter = 1
        parts.append("WCO:" + axis_values(g, wco))
    if g.report_ovr_counter > 0:
        g.report_ovr_counter -= 1
    else:
        g.report_ovr_counter = (REPORT_OVR_REFRESH_BUSY_COUNT if busy else REPORT_OVR_REFRESH_IDLE_COUNT) - 1
        parts.append(f"Ov:{g.f_override},{g.r_override},{g.spindle_override}")
        acc = g.accessory_state()
        if acc:
            parts.append("A:" + acc)
    parts.append("Enc:" + fmt_float(g.axes.encoder(actual[0]), 3))
    return "<" + "|".join(parts) + ">"


# -- $ reports ---------------------------------------------------------------------------
def build_info(g) -> list[str]:
    """``$I``: the version line with the stored build info, then the options."""
    return [f"[VER:{GRBL_VERSION}.{GRBL_VERSION_BUILD}:{g.build_info}]",
            f"[OPT:{g.build.option_codes()},{g.planner.size},{g.rx_size}]"]


def probe_parameters(g) -> str:
    return f"[PRB:{axis_values(g, g.gc.probe_position)}:{int(g.gc.probe_succeeded)}]"


def ngc_parameters(g) -> list[str]:
    """``$#``: G54-G59, G28, G30, G92, TLO, PRB."""
    gc = g.gc
    out = [f"[G{54 + n}:{axis_values(g, gc.coord_data[n])}]" for n in range(6)]
    out.append(f"[G28:{axis_values(g, gc.coord_data[6])}]")
    out.append(f"[G30:{axis_values(g, gc.coord_data[7])}]")
    out.append(f"[G92:{axis_values(g, gc.coord_offset)}]")
    out.append(f"[TLO:{axis_values(g, [gc.tool_length_offset])}]")
    out.append(probe_parameters(g))
    return out


def gcode_modes(g) -> str:
    """``$G``: ``[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]`` (report_gcode_modes)."""
    m = g.gc.modal
    motion = f"38.{m.motion - 140 + 2}" if m.motion >= 140 else str(m.motion)
    words = [f"G{motion}", f"G{54 + m.coord_select}", f"G{m.plane}", f"G{m.units}",
             f"G{m.distance}", f"G{m.feed_mode}"]
    if m.program_flow:
        words.append(f"M{m.program_flow}")
    words.append(f"M{m.spindle}")
    words.append("M8" if m.coolant_flood else "M9")
    words.append(f"T{g.gc.tool}")
    words.append(f"F{rate_value(g, g.gc.feed_rate)}")
    words.append(f"S{fmt_float(g.gc.spindle_speed, 0)}")
    return "[GC:" + " ".join(words) + "]"
