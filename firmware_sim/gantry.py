"""The gantry's firmware: a GRBL 1.1h subset as a pure state machine.

Axes: X = linear actuator (mm), Y = RX turntable (deg), Z = TX turntable (deg).
GRBL treats every axis as "mm"; here Y and Z units are degrees, so rates are
deg/min and accelerations deg/s^2 on those axes.

Interface (docs/architecture.md, "Emulator"): ``feed(bytes) -> bytes``
(immediate replies), ``advance(dt) -> bytes`` (virtual seconds; output produced
meanwhile), ``next_event() -> float | None``. No I/O, no wall clock; every
random draw comes from the numpy Generator passed in.

Timing model: each planner block runs a trapezoidal speed profile along the
straight line in (X, Y, Z), as GRBL plans it: the nominal speed and the
acceleration are the largest that keep every axis within its own $11x / $12x
limit. Blocks start and end at rest (exact stop; GRBL's junction blending is
not modelled). docs/protocol.md, section "Gantry (GRBL subset)", is the
line-by-line reference.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass

import numpy as np

VERSION = "1.1h"
BUILD_DATE = "20190830"
BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
RX_BUFFER_SIZE = 128          # bytes, as GRBL; 127 usable
RX_USABLE = RX_BUFFER_SIZE - 1
PLANNER_BLOCKS = 15           # usable planner blocks (BLOCK_BUFFER_SIZE 16 - 1)
LINE_BUFFER_SIZE = 80         # characters after stripping spaces and comments
MAX_STEP_RATE_HZ = 30000
INCH_MM = 25.4
N_AXIS = 3
AXES = "XYZ"

# GRBL 1.1 status codes used here (doc/csv/error_codes_en_US.csv)
E_EXPECTED_COMMAND_LETTER = 1
E_BAD_NUMBER_FORMAT = 2
E_INVALID_STATEMENT = 3
E_NEGATIVE_VALUE = 4
E_SETTING_DISABLED = 5
E_SETTING_STEP_PULSE_MIN = 6
E_IDLE_ERROR = 8
E_SYSTEM_GC_LOCK = 9
E_SOFT_LIMIT_ERROR = 10
E_OVERFLOW = 11
E_MAX_STEP_RATE_EXCEEDED = 12
E_TRAVEL_EXCEEDED = 15
E_INVALID_JOG_COMMAND = 16
E_UNSUPPORTED_COMMAND = 20
E_MODAL_GROUP_VIOLATION = 21
E_UNDEFINED_FEED_RATE = 22
E_COMMAND_VALUE_NOT_INTEGER = 23
E_AXIS_COMMAND_CONFLICT = 24
E_WORD_REPEATED = 25
E_NO_AXIS_WORDS = 26
E_INVALID_LINE_NUMBER = 27
E_VALUE_WORD_MISSING = 28
E_UNSUPPORTED_COORD_SYS = 29
E_G53_INVALID_MOTION_MODE = 30
E_AXIS_WORDS_EXIST = 31
E_UNUSED_WORDS = 36
E_MAX_VALUE_EXCEEDED = 38

# GRBL 1.1 alarm codes
ALARM_HARD_LIMIT = 1
ALARM_SOFT_LIMIT = 2
ALARM_ABORT_CYCLE = 3
ALARM_HOMING_FAIL_RESET = 6
ALARM_HOMING_FAIL_APPROACH = 9

#: The rig's firmware build defaults ($n -> value). World profiles override
#: them (``[gantry] settings``); ``$RST=$`` restores the overridden values.
DEFAULT_SETTINGS: dict[int, float] = {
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
_INT_SETTINGS = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 32}
_RPM_SETTINGS = {30, 31}
_BOOL_SETTINGS = {4, 5, 6, 13, 20, 21, 22, 32}

_REALTIME = re.compile(rb"[?!~\x18\x80-\xff]")
_EOL = re.compile(rb"[\r\n]")
_EPS = 1e-9


def _lround(x: float) -> int:
    """Round half away from zero (C lround, as GRBL converts targets to steps)."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def _fmt(x: float, nd: int) -> str:
    s = f"{x:.{nd}f}"
    return "0." + "0" * nd if s == "-0." + "0" * nd else s


def _read_number(s: str, i: int) -> tuple[float, int] | None:
    """GRBL's read_float: optional sign, digits with at most one '.'."""
    j = i
    if j < len(s) and s[j] in "+-":
        j += 1
    digits = dot = 0
    while j < len(s):
        c = s[j]
        if c.isdigit():
            digits += 1
        elif c == "." and not dot:
            dot = 1
        else:
            break
        j += 1
    if digits == 0:
        return None
    return float(s[i:j]), j


def _clean_line(raw: bytes) -> tuple[str, bool]:
    """GRBL's line pre-filter: drop whitespace, control chars, (comments), ;rest
    and '/', upper-case letters. Returns (line, overflowed)."""
    out = []
    paren = semi = False
    for b in raw:
        if semi:
            break
        if paren:
            if b == 0x29:
                paren = False
            continue
        if b <= 0x20 or b == 0x2F:
            continue
        if b == 0x28:
            paren = True
        elif b == 0x3B:
            semi = True
        else:
            out.append(chr(b).upper() if 0x61 <= b <= 0x7A else chr(b))
    return "".join(out), len(out) >= LINE_BUFFER_SIZE - 1


class _Ramp:
    """Speed profile along a block: phases of constant acceleration.

    ``s0`` (units along the block) and ``v0`` (units/s) at t = 0; phases are
    (duration s, acceleration units/s^2).
    """

    __slots__ = ("s0", "v0", "phases", "duration")

    def __init__(self, s0: float, v0: float, phases):
        self.s0 = s0
        self.v0 = v0
        self.phases = [(d, a) for d, a in phases if d > 0.0]
        self.duration = sum(d for d, _ in self.phases)

    @classmethod
    def trapezoid(cls, s0: float, length: float, vmax: float, accel: float) -> "_Ramp":
        """From rest over ``length`` units back to rest."""
        d_acc = vmax * vmax / (2.0 * accel)
        if 2.0 * d_acc >= length:
            vp = math.sqrt(accel * length)
            ta = vp / accel
            return cls(s0, 0.0, [(ta, accel), (ta, -accel)])
        ta = vmax / accel
        return cls(s0, 0.0, [(ta, accel), ((length - 2.0 * d_acc) / vmax, 0.0), (ta, -accel)])

    @classmethod
    def stop(cls, s0: float, v0: float, accel: float) -> "_Ramp":
        return cls(s0, v0, [(v0 / accel, -accel)])

    def state(self, t: float) -> tuple[float, float]:
        s, v = self.s0, self.v0
        for d, a in self.phases:
            if t <= d:
                return s + v * t + 0.5 * a * t * t, max(v + a * t, 0.0)
            s += v * d + 0.5 * a * d * d
            v += a * d
            t -= d
        return s, 0.0

    def time_at(self, target: float) -> float | None:
        """Seconds from t = 0 until s reaches ``target``; None if it never does."""
        s, v, t0 = self.s0, self.v0, 0.0
        for d, a in self.phases:
            s_end = s + v * d + 0.5 * a * d * d
            if target <= s_end + 1e-12:
                ds = target - s
                if ds <= 0.0:
                    return t0
                root = math.sqrt(max(v * v + 2.0 * a * ds, 0.0))
                if v + root <= 0.0:
                    return t0 + d
                return t0 + min(2.0 * ds / (v + root), d)
            s, v, t0 = s_end, v + a * d, t0 + d
        return None


@dataclass
class _Block:
    """One planner block: a straight move from ``start`` to ``target`` steps."""

    start: tuple[int, int, int]
    target: tuple[int, int, int]
    length: float           # units along the path
    vmax: float             # units/s
    accel: float            # units/s^2
    jog: bool
    miss: tuple[float, float, float]   # actual shortfall gained over the block
    spurious_f: float | None           # fraction where a spurious limit fires


class Gantry:
    """GRBL 1.1h subset driving a 3-axis rig (see module docstring).

    ``rng``: numpy Generator for the gantry-level faults. ``settings``: $n
    overrides (keys int or numeric str). ``encoder_resolution_mm``: the X
    encoder's quantum. ``missed_steps``: probability that an X move loses
    ``missed_steps_mm`` of travel; ``limit_hit``: probability per move of a
    spurious limit-switch trigger (ALARM:1 when $21 = 1). The physical axis
    (steps per unit, limit-switch positions) is fixed from the settings at
    construction; later ``$n=`` writes change only the firmware's idea of it.
    """

    def __init__(self, rng: np.random.Generator | None = None, settings=None,
                 encoder_resolution_mm: float = 0.5, missed_steps: float = 0.0,
                 missed_steps_mm: float = 0.0, limit_hit: float = 0.0):
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self.encoder_resolution_mm = float(encoder_resolution_mm)
        self.missed_steps = float(missed_steps)
        self.missed_steps_mm = float(missed_steps_mm)
        self.limit_hit = float(limit_hit)
        self.settings: dict[int, float] = dict(DEFAULT_SETTINGS)
        for key, value in (settings or {}).items():
            code = self._store_setting(int(key), float(value))
            if code:
                raise ValueError(f"gantry setting ${key}={value} rejected: error:{code}")
        self._build_defaults = dict(self.settings)
        spu = [self.settings[100 + i] for i in range(N_AXIS)]
        pull = self.settings[27]
        self._spu_phys = tuple(spu)
        # physical limit switches: home end at +pulloff, far end one pulloff past travel
        self._hi = tuple(pull for _ in range(N_AXIS))
        self._lo = tuple(-(self.settings[130 + i] + pull) for i in range(N_AXIS))
        self._steps = [0, 0, 0]
        self._offset = [0.0, 0.0, 0.0]   # actual - steps / spu_phys (units)
        self._coord = [[0.0] * N_AXIS for _ in range(6)]   # G54..G59 (EEPROM)
        self._startup = ["", ""]
        self._build_info = ""
        self._out = bytearray()
        self._reset_runtime()
        self._boot(power_on=True)

    # ------------------------------------------------------------ interface
    def feed(self, data: bytes) -> bytes:
        """Bytes from the host; returns the immediate replies."""
        pos = 0
        for m in _REALTIME.finditer(data):
            if m.start() > pos:
                self._receive(data[pos:m.start()])
            self._realtime(data[m.start()])
            pos = m.end()
        if pos < len(data):
            self._receive(data[pos:])
        return self._take()

    def advance(self, dt: float) -> bytes:
        """Let ``dt`` virtual seconds pass; returns the output produced."""
        left = max(float(dt), 0.0)
        for _ in range(100000):
            ev = self._time_to_event()
            if ev is None:
                break
            if ev > left + 1e-12:
                self._run(left)
                left = 0.0
                break
            self._run(ev)
            left -= ev
            self._handle_event()
            if left <= 1e-12:
                left = 0.0
        return self._take()

    def next_event(self) -> float | None:
        """Virtual seconds until something happens; None when idle."""
        ev = self._time_to_event()
        return None if ev is None else max(ev, 0.0)

    # ------------------------------------------------------------ public state
    @property
    def state(self) -> str:
        """GRBL state name as in the status report (``Hold:0``, ``Idle``, ...)."""
        if self._state == "Hold":
            return "Hold:1" if self._ramp is not None else "Hold:0"
        return self._state

    def machine_position(self) -> tuple[float, float, float]:
        """MPos as GRBL counts it (mm, deg, deg): whole steps / $10x."""
        steps = self._current_steps()
        return tuple(steps[i] / self.settings[100 + i] for i in range(N_AXIS))

    def actual_position(self) -> tuple[float, float, float]:
        """The axes' real positions (mm, deg, deg), home switch datum = 0."""
        f, b = self._progress()
        out = []
        for i in range(N_AXIS):
            if b is None:
                a = self._steps[i] / self._spu_phys[i] + self._offset[i]
            else:
                st = b.start[i] + (b.target[i] - b.start[i]) * f
                a = st / self._spu_phys[i] + self._offset[i] + b.miss[i] * f
            out.append(min(max(a, self._lo[i]), self._hi[i]))
        return tuple(out)

    def encoder_mm(self) -> float:
        """The X encoder: actual X quantised to ``encoder_resolution_mm``."""
        x = self.actual_position()[0]
        r = self.encoder_resolution_mm
        return _lround(x / r) * r if r > 0 else x

    def greeting(self) -> bytes:
        """What a freshly opened port shows: the banner (+ unlock hint in Alarm).
        Output only; no state changes (see docs/protocol.md, reset/reconnect)."""
        return BANNER + (b"[MSG:'$H'|'$X' to unlock]\r\n" if self._state == "Alarm" else b"")

    def power_cycle(self) -> bytes:
        """Hard reset (USB re-enumeration / DTR): step counters lost, banner."""
        actual = self.actual_position()
        self._out.clear()
        self._reset_runtime()
        self._steps = [0, 0, 0]
        self._offset = list(actual)
        self._boot(power_on=True)
        return self._take()

    # ------------------------------------------------------------ internals
    def _take(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def _say(self, line: str) -> None:
        self._out += line.encode("ascii") + b"\r\n"

    def _reset_runtime(self) -> None:
        self._state = "Idle"
        self._rx = bytearray()
        self._line = bytearray()
        self._line_overflow = False
        self._planner: deque[_Block] = deque()
        self._ramp: _Ramp | None = None
        self._t = 0.0
        self._holding = False
        self._held_s = 0.0
        self._jog_cancel = False
        self._pending_alarm = 0
        self._actions: list | None = None   # the line being executed
        self._timer = 0.0
        self._homing = None
        self._critical = False
        self._gc_reset()
        self._wco_counter = 0
        self._ovr_counter = 0

    def _gc_reset(self) -> None:
        """Parser state after reset: G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0."""
        self._motion = 0
        self._coord_sel = 0
        self._plane = 17
        self._inches = False
        self._incremental = False
        self._spindle = 5
        self._coolant = 9
        self._tool = 0
        self._feed = 0.0
        self._speed = 0.0
        self._g92 = [0.0] * N_AXIS
        self._sync_position()

    def _sync_position(self) -> None:
        steps = self._current_steps()
        self._gc_pos = [steps[i] / self.settings[100 + i] for i in range(N_AXIS)]
        self._pl_steps = list(steps)

    def _boot(self, power_on: bool) -> None:
        if power_on:
            self._state = "Alarm" if self.settings[22] else "Idle"
        self._out += BANNER
        if self._state == "Alarm":
            self._say("[MSG:'$H'|'$X' to unlock]")
        else:
            for n, line in enumerate(self._startup):
                if line:
                    code = self._execute_gcode(line, startup=True)
                    self._say(f">{line}:" + ("ok" if not code else f"error:{code}"))

    # -- reception and line execution
    def _receive(self, data: bytes) -> None:
        while data:
            room = RX_USABLE - len(self._rx)
            if room <= 0:
                return          # RX buffer overflow: GRBL loses the bytes
            self._rx += data[:room]
            data = data[room:]
            self._pump()

    def _pump(self) -> None:
        """Execute buffered lines until one has to wait."""
        while self._actions is None and self._state not in ("Sleep", "Home"):
            m = _EOL.search(self._rx)
            if m is None:
                if len(self._line) + len(self._rx) > 4 * LINE_BUFFER_SIZE:
                    self._line_overflow = True
                    self._line.clear()
                else:
                    self._line += self._rx
                self._rx.clear()
                return
            raw = bytes(self._line + self._rx[:m.start()])
            del self._rx[:m.end()]
            self._line.clear()
            overflow = self._line_overflow
            self._line_overflow = False
            self._execute_line(raw, overflow)

    def _reply(self, code: int) -> None:
        self._say("ok" if code == 0 else f"error:{code}")

    def _execute_line(self, raw: bytes, overflow: bool) -> None:
        text, over = _clean_line(raw)
        if overflow or over:
            self._reply(E_OVERFLOW)
        elif not text:
            self._reply(0)
        elif text[0] == "$":
            self._reply_or_wait(self._system(text))
        elif self._state in ("Alarm", "Jog"):
            self._reply(E_SYSTEM_GC_LOCK)
        else:
            self._reply_or_wait(self._execute_gcode(text))

    def _reply_or_wait(self, result) -> None:
        if isinstance(result, list):
            self._actions = result
            self._run_actions()
        elif result is not None:
            self._reply(result)

    def _run_actions(self) -> None:
        """Advance the current line's actions; reply ``ok`` when all are done."""
        acts = self._actions
        while acts:
            kind = acts[0][0]
            if kind == "sync":
                if self._planner or self._state in ("Hold", "Run", "Jog"):
                    return
            elif kind == "dwell":
                if acts[0][1] > 0.0:
                    self._timer = acts[0][1]
                    acts[0] = ("dwelling",)
                    return
            elif kind == "dwelling":
                if self._timer > 0.0:
                    return
            elif kind == "plan":
                if not self._plan_ready(acts[0]):
                    return
            elif kind == "call":
                acts[0][1]()
            elif kind == "pause":
                self._state = "Hold"
                self._holding = True
                acts[0] = ("paused",)
                return
            elif kind == "paused":
                return
            elif kind == "home":
                return
            acts.pop(0)
            if self._actions is not acts:   # an alarm or reset replaced the line
                return
        self._actions = None
        self._reply(0)

    def _plan_ready(self, act) -> bool:
        """The 'plan' action: soft-limit check once, then wait for a free block."""
        _, target, rate, checked, jog = act
        if not checked:
            if self.settings[20] and self._outside_travel(target):
                self._soft_limit()
                return False
            self._actions[0] = ("plan", target, rate, True, jog)
        if len(self._planner) >= PLANNER_BLOCKS:
            return False
        self._queue_block(target, rate, jog=jog)
        return True

    def _outside_travel(self, target) -> bool:
        return any(target[i] > _EPS or target[i] < -self.settings[130 + i] - _EPS
                   for i in range(N_AXIS))

    # -- system ($) commands
    def _system(self, t: str):
        st = self._state
        if t == "$":
            self._say("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            return 0
        c = t[1]
        if c == "J":
            if st not in ("Idle", "Jog"):
                return E_IDLE_ERROR
            if len(t) < 3 or t[2] != "=":
                return E_INVALID_STATEMENT
            return self._execute_gcode(t[3:], jog=True)
        if c in "$GCX":
            if len(t) != 2:
                return E_INVALID_STATEMENT
            if c == "$":
                if st in ("Run", "Hold", "Jog"):
                    return E_IDLE_ERROR
                for k in sorted(self.settings):
                    self._say(f"${k}={self._fmt_setting(k)}")
            elif c == "G":
                self._say(self._gc_line())
            elif c == "C":
                if st == "Check":
                    self._say("[MSG:Disabled]")
                    self._say("ok")
                    self._soft_reset()
                    return None
                if st != "Idle":
                    return E_IDLE_ERROR
                self._state = "Check"
                self._say("[MSG:Enabled]")
            elif c == "X":
                if st == "Alarm":
                    self._say("[MSG:Caution: Unlocked]")
                    self._state = "Idle"
                    self._critical = False
            return 0
        if st not in ("Idle", "Alarm"):
            return E_IDLE_ERROR
        if c == "#":
            if len(t) != 2:
                return E_INVALID_STATEMENT
            for n in range(6):
                self._say(f"[G{54 + n}:{self._fmt_vec(self._coord[n])}]")
            self._say("[G28:0.000,0.000,0.000]")
            self._say("[G30:0.000,0.000,0.000]")
            self._say(f"[G92:{self._fmt_vec(self._g92)}]")
            self._say("[TLO:0.000]")
            self._say("[PRB:0.000,0.000,0.000:0]")
            return 0
        if c == "H":
            if not self.settings[22]:
                return E_SETTING_DISABLED
            if len(t) != 2:
                return E_INVALID_STATEMENT
            return self._start_homing()
        if t == "$SLP":
            self._state = "Sleep"
            self._say("[MSG:Sleeping]")
            return 0
        if c == "I":
            if len(t) == 2:
                self._say(f"[VER:{VERSION}.{BUILD_DATE}:{self._build_info}]")
                self._say(f"[OPT:V,{PLANNER_BLOCKS},{RX_BUFFER_SIZE}]")
                return 0
            if t[2] != "=":
                return E_INVALID_STATEMENT
            self._build_info = t[3:]
            return 0
        if t.startswith("$RST="):
            what = t[5:]
            if what not in ("$", "#", "*"):
                return E_INVALID_STATEMENT
            if what in ("$", "*"):
                self.settings = dict(self._build_defaults)
            if what in ("#", "*"):
                self._coord = [[0.0] * N_AXIS for _ in range(6)]
            self._say("[MSG:Restoring defaults]")
            self._say("ok")
            self._soft_reset()
            return None
        if c == "N":
            if len(t) == 2:
                for n, line in enumerate(self._startup):
                    self._say(f"$N{n}={line}")
                return 0
            num = _read_number(t, 2)
            if num is None:
                return E_BAD_NUMBER_FORMAT
            n, j = num
            if j >= len(t) or t[j] != "=" or n not in (0, 1):
                return E_INVALID_STATEMENT
            if st != "Idle":
                return E_IDLE_ERROR
            line = t[j + 1:]
            if line:
                code = self._execute_gcode(line, startup=True)
                if code:
                    return code
            self._startup[int(n)] = line
            return 0
        if c.isalpha():
            return E_INVALID_STATEMENT
        num = _read_number(t, 1)
        if num is None:
            return E_BAD_NUMBER_FORMAT
        param, j = num
        if j >= len(t) or t[j] != "=":
            return E_INVALID_STATEMENT
        val = _read_number(t, j + 1)
        if val is None:
            return E_BAD_NUMBER_FORMAT
        value, k = val
        if k != len(t) or param != int(param) or param > 255:
            return E_INVALID_STATEMENT
        return self._store_setting(int(param), value)

    def _store_setting(self, n: int, value: float) -> int:
        """``$n=value``; returns a GRBL status code (0 = stored)."""
        if n not in DEFAULT_SETTINGS:
            return E_INVALID_STATEMENT
        if value < 0.0:
            return E_NEGATIVE_VALUE
        if n in _INT_SETTINGS:
            value = float(int(value))
        if n in _BOOL_SETTINGS:
            value = 1.0 if value else 0.0
        if n == 0 and value < 3:
            return E_SETTING_STEP_PULSE_MIN
        if 100 <= n <= 122 and value == 0.0:
            return E_INVALID_STATEMENT      # would leave the axis undefined
        if 100 <= n <= 112:
            axis = n % 10
            spu = value if n < 110 else self.settings[100 + axis]
            rate = value if n >= 110 else self.settings[110 + axis]
            if spu * rate > MAX_STEP_RATE_HZ * 60.0:
                return E_MAX_STEP_RATE_EXCEEDED
        if n == 20 and value and not self.settings[22]:
            return E_SOFT_LIMIT_ERROR
        self.settings[n] = value
        if n == 22 and not value:
            self.settings[20] = 0.0
        return 0

    def _fmt_setting(self, n: int) -> str:
        v = self.settings[n]
        if n in _INT_SETTINGS or n in _RPM_SETTINGS:
            return str(int(round(v)))
        return _fmt(v, 3)

    def _fmt_vec(self, v) -> str:
        if self.settings[13]:
            return ",".join(_fmt(x / INCH_MM, 4) for x in v)
        return ",".join(_fmt(x, 3) for x in v)

    def _gc_line(self) -> str:
        f = self._feed / INCH_MM if self._inches else self._feed
        ftxt = _fmt(f, 1) if self._inches else _fmt(f, 0)
        return (f"[GC:G{self._motion} G{54 + self._coord_sel} G{self._plane} "
                f"G{20 if self._inches else 21} G{91 if self._incremental else 90} G94 "
                f"M{self._spindle} M{self._coolant} T{self._tool} F{ftxt} S{_fmt(self._speed, 0)}]")

    # -- G-code
    def _execute_gcode(self, text: str, jog: bool = False, startup: bool = False):
        """Parse and validate one block; returns an error code or the actions."""
        words: list[tuple[str, float]] = []
        i = 0
        while i < len(text):
            letter = text[i]
            if not ("A" <= letter <= "Z"):
                return E_EXPECTED_COMMAND_LETTER
            num = _read_number(text, i + 1)
            if num is None:
                return E_BAD_NUMBER_FORMAT
            value, i = num
            words.append((letter, value))

        groups: set[str] = set()
        motion = None
        non_modal = None
        axis_cmd = None
        modal: dict[str, int] = {}
        mcodes: dict[str, int] = {}
        vals: dict[str, float] = {}
        for letter, value in words:
            if letter == "G":
                iv = int(value)
                mant = int(round(100 * (value - iv)))
                if iv in (0, 1, 80):
                    grp, axis_kind = "motion", "motion" if iv != 80 else None
                elif iv in (4, 10, 53, 92):
                    grp, axis_kind = "non_modal", "non_modal" if iv in (10, 92) else None
                elif iv in (17, 18, 19):
                    grp, axis_kind = "plane", None
                elif iv in (20, 21):
                    grp, axis_kind = "units", None
                elif iv in (90, 91):
                    grp, axis_kind = "distance", None
                elif iv == 94:
                    grp, axis_kind = "feed_mode", None
                elif iv == 40:
                    grp, axis_kind = "cutter", None
                elif iv == 49:
                    grp, axis_kind = "tlo", None
                elif 54 <= iv <= 59:
                    grp, axis_kind = "coord", None
                elif iv == 61:
                    grp, axis_kind = "path", None
                else:
                    return E_UNSUPPORTED_COMMAND
                if mant:
                    if iv == 92 and mant == 10:
                        iv = 921
                        axis_kind = None
                    elif 54 <= iv <= 59:
                        return E_UNSUPPORTED_COORD_SYS
                    elif iv in (90, 91, 17, 18, 19):
                        return E_UNSUPPORTED_COMMAND
                    else:
                        return E_COMMAND_VALUE_NOT_INTEGER
                if jog and grp not in ("units", "distance") and iv != 53:
                    return E_INVALID_JOG_COMMAND
                if grp in groups:
                    return E_MODAL_GROUP_VIOLATION
                groups.add(grp)
                if axis_kind:
                    if axis_cmd:
                        return E_AXIS_COMMAND_CONFLICT
                    axis_cmd = axis_kind
                if grp == "motion":
                    motion = iv
                elif grp == "non_modal":
                    non_modal = iv
                else:
                    modal[grp] = iv
            elif letter == "M":
                if jog:
                    return E_INVALID_JOG_COMMAND
                iv = int(value)
                if value != iv:
                    return E_COMMAND_VALUE_NOT_INTEGER
                if iv in (0, 1, 2, 30):
                    grp = "stop"
                elif iv in (3, 4, 5):
                    grp = "spindle"
                elif iv in (7, 8, 9):
                    grp = "coolant"
                else:
                    return E_UNSUPPORTED_COMMAND
                if grp in mcodes:
                    return E_MODAL_GROUP_VIOLATION
                mcodes[grp] = iv
            else:
                if letter not in "FIJKLNPRSTXYZ":
                    return E_UNSUPPORTED_COMMAND
                if jog and letter not in "FNXYZ":
                    return E_INVALID_JOG_COMMAND
                if letter in vals:
                    return E_WORD_REPEATED
                if letter in "FNPST" and value < 0.0:
                    return E_NEGATIVE_VALUE
                vals[letter] = value

        if "N" in vals and not (1 <= vals["N"] <= 9999999):
            return E_INVALID_LINE_NUMBER
        if "T" in vals and vals["T"] > 255:
            return E_MAX_VALUE_EXCEEDED
        if startup and (non_modal == 4 or "stop" in mcodes):
            return E_UNSUPPORTED_COMMAND
        inches = modal.get("units", 20 if self._inches else 21) == 20
        scale = INCH_MM if inches else 1.0
        incremental = modal.get("distance", 91 if self._incremental else 90) == 91
        axes = {a: vals[a] * scale for a in AXES if a in vals}
        new_motion = self._motion if motion is None else motion
        if jog:
            new_motion = 1
        # words each command consumes
        if any(w in vals for w in "IJKR"):
            return E_UNUSED_WORDS
        if "P" in vals and non_modal not in (4, 10):
            return E_UNUSED_WORDS
        if "L" in vals and non_modal != 10:
            return E_UNUSED_WORDS
        if non_modal == 4 and "P" not in vals:
            return E_VALUE_WORD_MISSING
        if non_modal == 10:
            if "L" not in vals or "P" not in vals:
                return E_VALUE_WORD_MISSING
            if vals["L"] not in (2, 20):
                return E_UNSUPPORTED_COMMAND
            if vals["P"] != int(vals["P"]) or vals["P"] > 6:
                return E_UNSUPPORTED_COORD_SYS
            if not axes:
                return E_NO_AXIS_WORDS
        if non_modal == 92 and not axes:
            return E_NO_AXIS_WORDS
        if non_modal == 53 and new_motion not in (0, 1):
            return E_G53_INVALID_MOTION_MODE
        if axes and axis_cmd is None and new_motion == 80:
            return E_AXIS_WORDS_EXIST
        moving = bool(axes) and non_modal not in (10, 92) and new_motion in (0, 1)
        feed = vals["F"] * scale if "F" in vals else (None if jog else self._feed)
        if jog:
            if feed is None or feed <= 0.0:
                return E_UNDEFINED_FEED_RATE
            if not axes:
                return E_NO_AXIS_WORDS
        elif moving and new_motion == 1 and not feed:
            return E_UNDEFINED_FEED_RATE

        coord_sel = modal.get("coord", 54 + self._coord_sel) - 54
        target = list(self._gc_pos)
        if moving:
            for k, a in enumerate(AXES):
                if a in axes:
                    if non_modal == 53:
                        target[k] = axes[a]
                    elif incremental:
                        target[k] = self._gc_pos[k] + axes[a]
                    else:
                        target[k] = axes[a] + self._coord[coord_sel][k] + self._g92[k]
        if jog:
            if self.settings[20] and self._outside_travel(target):
                return E_TRAVEL_EXCEEDED
            self._gc_pos = target
            return [("plan", tuple(target), feed, True, True)]

        # validated: commit the modal state
        if "F" in vals:
            self._feed = feed
        if "S" in vals:
            self._speed = vals["S"]
        if "T" in vals:
            self._tool = int(vals["T"])
        self._spindle = mcodes.get("spindle", self._spindle)
        self._coolant = mcodes.get("coolant", self._coolant)
        self._plane = modal.get("plane", self._plane)
        self._inches = inches
        self._incremental = incremental
        self._motion = new_motion
        check = self._state == "Check"
        acts: list = []
        if non_modal == 4 and not check:
            acts += [("sync",), ("dwell", vals["P"])]
        if coord_sel != self._coord_sel or non_modal in (10, 92, 921):
            if not check:
                acts.append(("sync",))
            acts.append(("call", self._wco_setter(coord_sel, non_modal, vals, axes)))
        if moving:
            self._gc_pos = target
            if not check:
                acts.append(("plan", tuple(target), None if new_motion == 0 else feed, False, False))
        stop = mcodes.get("stop")
        if stop is not None and not check:
            acts.append(("sync",))
            if stop in (0, 1):
                acts.append(("pause",))
            else:
                acts.append(("call", self._program_end))
        if startup:
            for act in acts:
                if act[0] == "call":
                    act[1]()
                elif act[0] == "plan":
                    self._queue_block(act[1], act[2], jog=False)
            return 0
        return acts

    def _wco_setter(self, coord_sel, non_modal, vals, axes):
        def apply():
            self._coord_sel = coord_sel
            if non_modal == 10:
                p = int(vals["P"])
                n = coord_sel if p == 0 else p - 1
                for k, a in enumerate(AXES):
                    if a in axes:
                        if vals["L"] == 20:
                            self._coord[n][k] = self._gc_pos[k] - self._g92[k] - axes[a]
                        else:
                            self._coord[n][k] = axes[a]
            elif non_modal == 92:
                for k, a in enumerate(AXES):
                    if a in axes:
                        self._g92[k] = self._gc_pos[k] - self._coord[coord_sel][k] - axes[a]
            elif non_modal == 921:
                self._g92 = [0.0] * N_AXIS
            self._wco_counter = 0
        return apply

    def _program_end(self) -> None:
        self._motion = 1
        self._coord_sel = 0
        self._plane = 17
        self._incremental = False
        self._spindle = 5
        self._coolant = 9
        self._say("[MSG:Pgm End]")

    # -- planner and motion
    def _queue_block(self, target, rate, jog: bool) -> None:
        """Append a block from the planner position to ``target`` (machine units);
        ``rate`` units/min (None: rapid)."""
        spu = [self.settings[100 + i] for i in range(N_AXIS)]
        tsteps = tuple(_lround(target[i] * spu[i]) for i in range(N_AXIS))
        start = tuple(self._pl_steps)
        delta = [(tsteps[i] - start[i]) / spu[i] for i in range(N_AXIS)]
        length = math.sqrt(sum(d * d for d in delta))
        if tsteps == start or length == 0.0:
            return
        vmax = math.inf
        accel = math.inf
        for i in range(N_AXIS):
            u = abs(delta[i]) / length
            if u > 0.0:
                vmax = min(vmax, self.settings[110 + i] / 60.0 / u)
                accel = min(accel, self.settings[120 + i] / u)
        if rate is not None:
            vmax = min(vmax, rate / 60.0)
        miss = [0.0, 0.0, 0.0]
        dx_phys = (tsteps[0] - start[0]) / self._spu_phys[0]
        if dx_phys != 0.0 and self._rng.random() < self.missed_steps:
            miss[0] = -math.copysign(min(self.missed_steps_mm, abs(dx_phys)), dx_phys)
        spurious = None
        if self._rng.random() < self.limit_hit:
            spurious = float(self._rng.random())
        self._planner.append(_Block(start, tsteps, length, vmax, accel, jog, tuple(miss), spurious))
        self._pl_steps = list(tsteps)
        if self._state == "Idle":
            self._start_block()

    def _start_block(self) -> None:
        b = self._planner[0]
        self._ramp = _Ramp.trapezoid(0.0, b.length, b.vmax, b.accel)
        self._t = 0.0
        self._state = "Jog" if b.jog else "Run"

    def _progress(self) -> tuple[float, _Block | None]:
        """(fraction done, executing block) -- block None when at rest between blocks."""
        if not self._planner:
            return 0.0, None
        b = self._planner[0]
        if self._ramp is None:
            s = self._held_s
        else:
            s = self._ramp.state(self._t)[0]
        return min(max(s / b.length, 0.0), 1.0), b

    def _current_steps(self) -> list[int]:
        f, b = self._progress()
        if b is None:
            return list(self._steps)
        return [_lround(b.start[i] + (b.target[i] - b.start[i]) * f) for i in range(N_AXIS)]

    def _speed_now(self) -> float:
        if self._ramp is None:
            return 0.0
        return self._ramp.state(self._t)[1]

    def _stop_block_at(self, f: float) -> None:
        """Finish the executing block at fraction ``f`` (1.0: completed)."""
        b = self._planner.popleft()
        for i in range(N_AXIS):
            st = b.start[i] + (b.target[i] - b.start[i]) * f
            steps = b.target[i] if f >= 1.0 else _lround(st)
            actual = st / self._spu_phys[i] + self._offset[i] + b.miss[i] * f
            actual = min(max(actual, self._lo[i]), self._hi[i])
            self._steps[i] = steps
            self._offset[i] = actual - steps / self._spu_phys[i]
        self._ramp = None
        self._held_s = 0.0

    def _limit_trigger_s(self, b: _Block) -> float | None:
        """Path position where a limit switch fires (hard limits on), or None."""
        if not self.settings[21]:
            return None
        best = b.spurious_f
        for i in range(N_AXIS):
            slope = (b.target[i] - b.start[i]) / self._spu_phys[i] + b.miss[i]
            a0 = b.start[i] / self._spu_phys[i] + self._offset[i]
            if slope > 0.0:
                f = (self._hi[i] - a0) / slope
            elif slope < 0.0:
                f = (self._lo[i] - a0) / slope
            else:
                continue
            if 0.0 <= f < 1.0 and (best is None or f < best):
                best = f
        return None if best is None else best * b.length

    def _time_to_event(self) -> float | None:
        cands = []
        if self._ramp is not None:
            cands.append(self._ramp.duration - self._t)
            trig = self._limit_trigger_s(self._planner[0])
            if trig is not None:
                ta = self._ramp.time_at(trig)
                if ta is not None and ta >= self._t - 1e-12:
                    cands.append(ta - self._t)
        if self._actions and self._actions[0][0] == "dwelling":
            cands.append(self._timer)
        if self._homing is not None:
            cands.append(self._timer)
        return min(cands) if cands else None

    def _run(self, dt: float) -> None:
        if self._ramp is not None:
            self._t += dt
        if self._timer > 0.0:
            self._timer = max(self._timer - dt, 0.0)

    def _handle_event(self) -> None:
        if self._homing is not None and self._timer <= 1e-12:
            self._finish_homing()
        elif self._actions and self._actions[0][0] == "dwelling" and self._timer <= 1e-12:
            self._run_actions()
            self._pump()
        if self._ramp is None:
            return
        b = self._planner[0]
        trig = self._limit_trigger_s(b)
        if trig is not None:
            ta = self._ramp.time_at(trig)
            if ta is not None and ta <= self._t + 1e-12:
                self._hard_limit(trig / b.length)
                return
        if self._t < self._ramp.duration - 1e-12:
            return
        if self._holding:
            self._held_s = self._ramp.state(self._ramp.duration)[0]
            self._ramp = None
            if self._pending_alarm == ALARM_SOFT_LIMIT:
                self._soft_limit()
            elif self._jog_cancel:
                self._finish_jog_cancel()
        else:
            self._stop_block_at(1.0)
            if self._planner:
                self._start_block()
            else:
                self._state = "Idle"
            self._continue()

    def _continue(self) -> None:
        if self._actions is not None:
            self._run_actions()
        self._pump()

    # -- realtime commands
    def _realtime(self, c: int) -> None:
        if c == 0x3F:        # '?'
            self._status_report()
        elif c == 0x21:      # '!'
            self._feed_hold()
        elif c == 0x7E:      # '~'
            self._cycle_start()
        elif c == 0x18:
            self._soft_reset()
        elif c == 0x85:
            if self._state == "Jog":
                self._begin_stop(jog_cancel=True)
        # other extended-ASCII bytes (overrides, door) are dropped

    def _begin_stop(self, jog_cancel: bool = False) -> None:
        """Decelerate the executing block to rest (feed hold / jog cancel)."""
        if jog_cancel:
            self._jog_cancel = True
        if self._ramp is not None:
            s, v = self._ramp.state(self._t)
            b = self._planner[0]
            self._ramp = _Ramp.stop(s, v, b.accel)
            self._t = 0.0
        if not jog_cancel:
            self._state = "Hold"
        self._holding = True
        if self._ramp is None and jog_cancel:
            self._finish_jog_cancel()

    def _finish_jog_cancel(self) -> None:
        f, b = self._progress()
        if b is not None:
            self._stop_block_at(f)
        self._planner.clear()
        self._holding = False
        self._jog_cancel = False
        self._state = "Idle"
        self._sync_position()
        self._continue()

    def _feed_hold(self) -> None:
        st = self._state
        if st == "Run":
            self._begin_stop()
        elif st == "Jog":
            self._begin_stop(jog_cancel=True)
        elif st == "Idle":
            self._state = "Hold"
            self._holding = True

    def _cycle_start(self) -> None:
        if self._state != "Hold" or self._ramp is not None:
            return
        self._holding = False
        if self._actions and self._actions[0][0] == "paused":
            self._actions.pop(0)
        if self._planner:
            b = self._planner[0]
            s = self._held_s
            self._ramp = _Ramp.trapezoid(s, b.length - s, b.vmax, b.accel) \
                if b.length - s > 1e-12 else _Ramp(s, 0.0, [])
            self._t = 0.0
            self._state = "Jog" if b.jog else "Run"
        else:
            self._state = "Idle"
        self._continue()

    def _soft_reset(self) -> None:
        """0x18: abort everything; ALARM:3 if the machine was moving."""
        alarm = 0
        if self._state == "Home":
            alarm = ALARM_HOMING_FAIL_RESET
        elif self._state in ("Run", "Jog") or (self._state == "Hold" and self._ramp is not None):
            alarm = ALARM_ABORT_CYCLE
        f, b = self._progress()
        if b is not None:
            self._stop_block_at(f)
        prior = self._state
        self._reset_runtime()
        if alarm:
            self._say(f"ALARM:{alarm}")
        if alarm or prior in ("Alarm", "Sleep"):
            self._state = "Alarm"
        self._boot(power_on=False)

    # -- alarms
    def _raise_alarm(self, code: int) -> None:
        self._planner.clear()
        self._ramp = None
        self._held_s = 0.0
        self._holding = False
        self._jog_cancel = False
        self._pending_alarm = 0
        self._homing = None
        self._timer = 0.0
        self._state = "Alarm"
        self._critical = True
        self._sync_position()
        self._say(f"ALARM:{code}")
        self._say("[MSG:Reset to continue]")

    def _soft_limit(self) -> None:
        """Target outside $130-$132: stop in control (hold), then ALARM:2."""
        if self._ramp is not None:
            self._pending_alarm = ALARM_SOFT_LIMIT
            if not self._holding:
                self._begin_stop()
            return
        f, b = self._progress()
        if b is not None:
            self._stop_block_at(f)
        self._actions = None
        self._raise_alarm(ALARM_SOFT_LIMIT)
        self._reply(0)
        self._pump()

    def _hard_limit(self, f: float) -> None:
        """A limit switch closed with $21 = 1: immediate stop, ALARM:1."""
        self._stop_block_at(f)
        waiting = self._actions is not None
        self._actions = None
        self._raise_alarm(ALARM_HARD_LIMIT)
        if waiting:
            self._reply(E_SYSTEM_GC_LOCK)
        self._pump()

    # -- homing
    def _start_homing(self):
        """``$H``: Z cycle, then X and Y together; ``ok`` when done."""
        s = self.settings
        seek, locate = s[25] / 60.0, s[24] / 60.0
        pull, debounce = s[27], s[26] / 1000.0
        actual = self.actual_position()
        times = []
        for i in range(N_AXIS):
            d = self._hi[i] - actual[i]
            if d > 1.5 * s[130 + i] + _EPS:
                times.append(None)
            else:
                times.append(d / seek + pull / seek + 2 * pull / locate + 3 * debounce)
        if times[2] is None:
            fail_after = 1.5 * s[132] / seek
        elif times[0] is None or times[1] is None:
            search = [1.5 * s[130 + i] / seek for i in (0, 1) if times[i] is None]
            fail_after = times[2] + max(search)
        else:
            fail_after = None
        self._state = "Home"
        self._critical = False
        if fail_after is None:
            self._timer = times[2] + max(times[0], times[1])
            self._homing = "ok"
        else:
            self._timer = fail_after
            self._homing = "fail"
        return [("home",)]

    def _finish_homing(self) -> None:
        result = self._homing
        self._homing = None
        self._timer = 0.0
        if result == "fail":
            self._actions = None
            self._reset_runtime()
            self._state = "Alarm"
            self._say(f"ALARM:{ALARM_HOMING_FAIL_APPROACH}")
            self._boot(power_on=False)
            return
        self._steps = [0, 0, 0]
        self._offset = [0.0, 0.0, 0.0]
        self._state = "Idle"
        self._sync_position()
        self._actions = None
        self._reply(0)
        for line in self._startup:
            if line:
                code = self._execute_gcode(line, startup=True)
                self._say(f">{line}:" + ("ok" if not code else f"error:{code}"))
        self._pump()

    # -- status report
    def _status_report(self) -> None:
        st = self.state
        steps = self._current_steps()
        mpos = [steps[i] / self.settings[100 + i] for i in range(N_AXIS)]
        wco = [self._coord[self._coord_sel][i] + self._g92[i] for i in range(N_AXIS)]
        parts = [st]
        if int(self.settings[10]) & 1:
            parts.append("MPos:" + self._fmt_vec(mpos))
        else:
            parts.append("WPos:" + self._fmt_vec([mpos[i] - wco[i] for i in range(N_AXIS)]))
        if int(self.settings[10]) & 2:
            parts.append(f"Bf:{PLANNER_BLOCKS - len(self._planner)},{RX_USABLE - len(self._rx)}")
        feed = self._speed_now() * 60.0
        if self.settings[13]:
            feed /= INCH_MM
        parts.append(f"FS:{_fmt(feed, 0)},{_fmt(self._speed if self._spindle != 5 else 0.0, 0)}")
        busy = self._state in ("Run", "Hold", "Jog", "Home")
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = (30 if busy else 10) - 1
            if self._ovr_counter == 0:
                self._ovr_counter = 1
            parts.append("WCO:" + self._fmt_vec(wco))
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = (20 if busy else 10) - 1
            parts.append("Ov:100,100,100")
        parts.append("Enc:" + _fmt(self.encoder_mm(), 3))
        self._out += ("<" + "|".join(parts) + ">\r\n").encode("ascii")
