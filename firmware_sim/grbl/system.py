"""System states (``system.h`` STATE_*) and the ``$`` commands (``system.c``).

`execute_line` is system_execute_line: a job (see firmware_sim.jobs) that
returns the status to answer, or None when the controller answers nothing
(it reset, or a critical alarm locked it).
"""

from __future__ import annotations

from enum import Enum

from . import gcode, limits, report
from .config import N_STARTUP_LINE
from .protocol import read_float
from .report import Status


class State(Enum):
    """sys.state (system.h STATE_*); the value is the name a status report prints."""

    IDLE = "Idle"
    ALARM = "Alarm"
    CHECK_MODE = "Check"
    HOMING = "Home"
    CYCLE = "Run"
    HOLD = "Hold"
    JOG = "Jog"
    SAFETY_DOOR = "Door"
    SLEEP = "Sleep"


def execute_line(g, line: str):
    """system_execute_line: one ``$`` line (upper-cased, without spaces)."""
    st = g.state
    c = line[1] if len(line) > 1 else ""
    # phase 1: commands allowed in every state ($, $J, $$, $G, $C, $X)
    if c == "":
        g.say(report.HELP)
        return Status.OK
    if c == "J":
        if st is not State.IDLE and st is not State.JOG:
            return Status.IDLE_ERROR
        if line[2:3] != "=":
            return Status.INVALID_STATEMENT
        return (yield from gcode.execute_line(g, line[3:], jog=True))
    if c in "$GCX":
        if len(line) != 2:
            return Status.INVALID_STATEMENT
        if c == "$":
            if st is State.CYCLE or st is State.HOLD:
                return Status.IDLE_ERROR             # takes too long to print during a cycle
            for text in g.settings.dump():
                g.say(text)
        elif c == "G":
            g.say(report.gcode_modes(g))
        elif c == "C":
            if st is State.CHECK_MODE:
                g.request_reset()
                g.say_msg(report.MSG_DISABLED)
            elif st is not State.IDLE:
                return Status.IDLE_ERROR
            else:
                g.state = State.CHECK_MODE
                g.say_msg(report.MSG_ENABLED)
        elif st is State.ALARM:                       # $X
            g.say_msg(report.MSG_ALARM_UNLOCK)
            g.state = State.IDLE                      # the startup lines do not run
        return Status.OK
    # phase 2: the rest only in Idle or Alarm
    if st is not State.IDLE and st is not State.ALARM:
        return Status.IDLE_ERROR
    if c == "#":
        if len(line) != 2:
            return Status.INVALID_STATEMENT
        for text in report.ngc_parameters(g):
            g.say(text)
        return Status.OK
    if c == "H":
        if not g.settings.homing_enable:
            return Status.SETTING_DISABLED
        if len(line) != 2:
            return Status.INVALID_STATEMENT          # no HOMING_SINGLE_AXIS_COMMANDS
        return (yield from limits.homing_cycle(g))
    if c == "S":
        if line != "$SLP":
            return Status.INVALID_STATEMENT
        g.request_sleep()                             # 'ok' first, then [MSG:Sleeping]
        return Status.OK
    if c == "I":
        if len(line) == 2:
            for text in report.build_info(g):
                g.say(text)
        elif line[2] != "=":
            return Status.INVALID_STATEMENT
        else:
            g.build_info = line[3:]
        return Status.OK
    if c == "R":
        if len(line) != 6 or not line.startswith("$RST=") or line[5] not in "$#*":
            return Status.INVALID_STATEMENT
        g.restore(line[5])
        g.say_msg(report.MSG_RESTORE_DEFAULTS)
        g.request_reset()
        return Status.OK
    store_startup = False
    if c == "N":
        if len(line) == 2:
            for n, text in enumerate(g.startup_lines):
                g.say(f"$N{n}={text}")
            return Status.OK
        if st is not State.IDLE:
            return Status.IDLE_ERROR                  # stored only when Idle (no motion in Alarm)
        store_startup = True
    # phase 3: $n=value and $Nn=line
    num = read_float(line, 2 if store_startup else 1)
    if num is None:
        return Status.BAD_NUMBER_FORMAT
    param, i = num
    if line[i:i + 1] != "=":
        return Status.INVALID_STATEMENT
    if store_startup:
        n = int(param)
        if not 0 <= n < N_STARTUP_LINE:
            return Status.INVALID_STATEMENT          # stock writes past the EEPROM slots
        block = line[i + 1:]
        code = yield from gcode.execute_line(g, block)   # validated by running it, as stock
        if code:
            return code
        g.startup_lines[n] = block
        return Status.OK
    val = read_float(line, i + 1)
    if val is None:
        return Status.BAD_NUMBER_FORMAT
    value, k = val
    if k != len(line) or param > 255:
        return Status.INVALID_STATEMENT
    return g.settings.store(int(param), value, g.build)
