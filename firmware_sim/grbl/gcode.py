"""The G-code parser (``gcode.c``): parse a block, check it, execute it.

`execute_line` follows gc_execute_line's steps: STEP 1 copy the modal state,
STEP 2 import the words (modal-group, repeat and sign checks), STEP 3 check
the block as a whole and convert its values to machine millimetres, STEP 4
execute in the order of execution. It is a job (firmware_sim.jobs): it waits
where GRBL blocks (a full planner, a buffer sync, a dwell, a program pause)
and returns the status code to answer, or None when the controller answers
nothing (a soft-limit alarm locked it).

Supported as in 1.1h: G0 G1 G2 G3 G4 G10 L2/L20 G17-G19 G20 G21 G28 G28.1 G30
G30.1 G38.2-G38.5 G40 G43.1 G49 G53 G54-G59 G61 G80 G90 G91 G91.1 G92 G92.1
G93 G94, M0 M1 M2 M30 M3 M4 M5 M8 M9 (M7 only with ENABLE_M7: not in this
build), F I J K L N P R S T X Y Z.
"""

from __future__ import annotations

import math

from . import motion
from .planner import lround
from .config import AXES, MAX_LINE_NUMBER, MAX_TOOL_NUMBER, MM_PER_INCH, N_AXIS, N_COORDINATE_SYSTEM
from .protocol import read_float
from .report import Status

# motion modes, non-modal commands, program flow (gcode.h)
MOTION_SEEK, MOTION_LINEAR, MOTION_CW_ARC, MOTION_CCW_ARC = 0, 1, 2, 3
MOTION_PROBE_TOWARD, MOTION_PROBE_TOWARD_NO_ERROR = 140, 141
MOTION_PROBE_AWAY, MOTION_PROBE_AWAY_NO_ERROR = 142, 143
MOTION_NONE = 80
NON_MODAL_DWELL, NON_MODAL_SET_COORDINATE_DATA = 4, 10
NON_MODAL_GO_HOME_0, NON_MODAL_SET_HOME_0 = 28, 38
NON_MODAL_GO_HOME_1, NON_MODAL_SET_HOME_1 = 30, 40
NON_MODAL_ABSOLUTE_OVERRIDE = 53
NON_MODAL_SET_COORDINATE_OFFSET, NON_MODAL_RESET_COORDINATE_OFFSET = 92, 102
PROGRAM_FLOW_RUNNING, PROGRAM_FLOW_PAUSED = 0, 3
PROGRAM_FLOW_COMPLETED_M2, PROGRAM_FLOW_COMPLETED_M30 = 2, 30
SETTING_INDEX_G28, SETTING_INDEX_G30 = 6, 7
TOOL_LENGTH_OFFSET_AXIS = 2   # Z

# axis command kinds
AXIS_COMMAND_NONE, AXIS_COMMAND_NON_MODAL, AXIS_COMMAND_MOTION_MODE, AXIS_COMMAND_TOOL_LENGTH_OFFSET = 0, 1, 2, 3

# modal groups (the bit each occupies in command_words)
G0_NON_MODAL, G1_MOTION, G2_PLANE, G3_DISTANCE, G4_ARC_DISTANCE, G5_FEED_MODE = 0, 1, 2, 3, 4, 5
G6_UNITS, G7_CUTTER, G8_TOOL_LENGTH, G12_COORD, G13_CONTROL = 6, 7, 8, 9, 10
M4_STOPPING, M7_SPINDLE, M8_COOLANT = 11, 12, 13
_JOG_GROUPS = (1 << G3_DISTANCE) | (1 << G6_UNITS) | (1 << G0_NON_MODAL)

_VALUE_LETTERS = "FIJKLNPRSTXYZ"
W = {c: 1 << i for i, c in enumerate(_VALUE_LETTERS)}   # value_words bits
W_F, W_I, W_J, W_K, W_L, W_N, W_P, W_R, W_S, W_T, W_X, W_Y, W_Z = (W[c] for c in _VALUE_LETTERS)


class Modal:
    """gc_modal_t: the modal state (G and M words in force), in the codes $G prints."""

    __slots__ = ("motion", "feed_mode", "units", "distance", "plane", "coord_select",
                 "tool_length_dynamic", "spindle", "coolant_flood", "program_flow")

    def __init__(self) -> None:
        self.motion = MOTION_SEEK
        self.feed_mode = 94          # G93 inverse time / G94 units per minute
        self.units = 21              # G20 inches / G21 mm
        self.distance = 90           # G90 absolute / G91 incremental
        self.plane = 17              # G17 / G18 / G19
        self.coord_select = 0        # 0-5: G54-G59
        self.tool_length_dynamic = False   # G43.1 / G49
        self.spindle = 5             # M3 / M4 / M5
        self.coolant_flood = False   # M8 / M9
        self.program_flow = PROGRAM_FLOW_RUNNING

    def copy(self) -> "Modal":
        m = Modal.__new__(Modal)
        m.motion, m.feed_mode, m.units, m.distance, m.plane = \
            self.motion, self.feed_mode, self.units, self.distance, self.plane
        m.coord_select, m.tool_length_dynamic, m.spindle, m.coolant_flood, m.program_flow = \
            self.coord_select, self.tool_length_dynamic, self.spindle, self.coolant_flood, \
            self.program_flow
        return m


class ParserState:
    """gc_state plus the coordinate data GRBL keeps in EEPROM (``coord_data``:
    G54-G59, then G28 and G30, machine mm). gc_init() is ``ParserState(coord_data)``."""

    def __init__(self, coord_data: list[list[float]]):
        self.modal = Modal()
        self.feed_rate = 0.0          # mm/min (or 1/min in G93)
        self.spindle_speed = 0.0
        self.tool = 0
        self.line_number = 0
        self.position = [0.0] * N_AXIS          # where the parser thinks the tool is (machine mm)
        self.coord_data = coord_data
        self.coord_system = list(coord_data[0])   # the active G54-G59 offset
        self.coord_offset = [0.0] * N_AXIS      # G92
        self.tool_length_offset = 0.0           # G43.1 on Z
        self.probe_position = [0.0] * N_AXIS
        self.probe_succeeded = False

    def work_offset(self) -> list[float]:
        """WCO: coordinate system + G92 (+ tool length on Z)."""
        w = [self.coord_system[i] + self.coord_offset[i] for i in range(N_AXIS)]
        w[TOOL_LENGTH_OFFSET_AXIS] += self.tool_length_offset
        return w


class _Block:
    """parser_block_t: one block's words (values in the block's own units until STEP 3)."""

    __slots__ = ("modal", "non_modal", "f", "ijk", "l", "n", "p", "r", "s", "t", "xyz")

    def __init__(self, modal: Modal):
        self.modal = modal
        self.non_modal = 0
        self.f = self.p = self.r = self.s = 0.0
        self.l = self.n = self.t = 0
        self.ijk = [0.0] * N_AXIS
        self.xyz = [0.0] * N_AXIS


def execute_line(g, line: str, *, jog: bool = False):
    """gc_execute_line for one filtered block (``jog``: the part after ``$J=``)."""
    gc = g.gc
    # -- STEP 1: the block starts from the current modes
    block = _Block(gc.modal.copy())
    if jog:
        block.modal.motion = MOTION_LINEAR
        block.modal.feed_mode = 94
    axis_command = AXIS_COMMAND_NONE
    axis_words = ijk_words = 0
    command_words = value_words = 0
    probe_away = probe_no_error = arc_clockwise = False

    # -- STEP 2: import the words
    i, n = 0, len(line)
    while i < n:
        letter = line[i]
        if not ("A" <= letter <= "Z"):
            return Status.EXPECTED_COMMAND_LETTER
        num = read_float(line, i + 1)
        if num is None:
            return Status.BAD_NUMBER_FORMAT
        value, i = num
        int_value = int(value)
        mantissa = lround(100 * (value - int_value))     # C round(): catches G0.5 and 1e-7 noise
        if letter == "G":
            if int_value in (10, 28, 30, 92) or int_value in (4, 53):
                if int_value in (10, 28, 30, 92) and mantissa == 0:
                    if axis_command:
                        return Status.GCODE_AXIS_COMMAND_CONFLICT
                    axis_command = AXIS_COMMAND_NON_MODAL
                group = G0_NON_MODAL
                block.non_modal = int_value
                if int_value in (28, 30, 92):
                    if mantissa not in (0, 10):
                        return Status.GCODE_UNSUPPORTED_COMMAND
                    block.non_modal += mantissa
                    mantissa = 0
            elif int_value in (0, 1, 2, 3, 38, 80):
                if int_value != 80:
                    if axis_command:
                        return Status.GCODE_AXIS_COMMAND_CONFLICT
                    axis_command = AXIS_COMMAND_MOTION_MODE
                group = G1_MOTION
                block.modal.motion = int_value
                if int_value == 38:
                    if mantissa not in (20, 30, 40, 50):
                        return Status.GCODE_UNSUPPORTED_COMMAND
                    block.modal.motion += mantissa // 10 + 100
                    mantissa = 0
            elif int_value in (17, 18, 19):
                group = G2_PLANE
                block.modal.plane = int_value
            elif int_value in (90, 91):
                if mantissa == 0:
                    group = G3_DISTANCE
                    block.modal.distance = int_value
                else:
                    group = G4_ARC_DISTANCE
                    if mantissa != 10 or int_value == 90:
                        return Status.GCODE_UNSUPPORTED_COMMAND    # G90.1
                    mantissa = 0                                    # G91.1: the default
            elif int_value in (93, 94):
                group = G5_FEED_MODE
                block.modal.feed_mode = int_value
            elif int_value in (20, 21):
                group = G6_UNITS
                block.modal.units = int_value
            elif int_value == 40:
                group = G7_CUTTER
            elif int_value in (43, 49):
                group = G8_TOOL_LENGTH
                if axis_command:
                    return Status.GCODE_AXIS_COMMAND_CONFLICT
                axis_command = AXIS_COMMAND_TOOL_LENGTH_OFFSET
                if int_value == 49:
                    block.modal.tool_length_dynamic = False
                elif mantissa == 10:
                    block.modal.tool_length_dynamic = True
                else:
                    return Status.GCODE_UNSUPPORTED_COMMAND        # G43 without .1
                mantissa = 0
            elif 54 <= int_value <= 59:
                group = G12_COORD
                block.modal.coord_select = int_value - 54
            elif int_value == 61:
                group = G13_CONTROL
                if mantissa != 0:
                    return Status.GCODE_UNSUPPORTED_COMMAND        # G61.1
            else:
                return Status.GCODE_UNSUPPORTED_COMMAND
            if mantissa > 0:
                return Status.GCODE_COMMAND_VALUE_NOT_INTEGER
            if command_words & (1 << group):
                return Status.GCODE_MODAL_GROUP_VIOLATION
            command_words |= 1 << group
        elif letter == "M":
            if mantissa > 0:
                return Status.GCODE_COMMAND_VALUE_NOT_INTEGER
            if int_value in (0, 1, 2, 30):
                group = M4_STOPPING
                if int_value == 0:
                    block.modal.program_flow = PROGRAM_FLOW_PAUSED
                elif int_value != 1:                               # M1: optional stop, ignored
                    block.modal.program_flow = int_value
            elif int_value in (3, 4, 5):
                group = M7_SPINDLE
                block.modal.spindle = int_value
            elif int_value in (8, 9):                              # M7: no ENABLE_M7
                group = M8_COOLANT
                block.modal.coolant_flood = int_value == 8
            else:
                return Status.GCODE_UNSUPPORTED_COMMAND
            if command_words & (1 << group):
                return Status.GCODE_MODAL_GROUP_VIOLATION
            command_words |= 1 << group
        else:
            k = _VALUE_LETTERS.find(letter)
            if k < 0:
                return Status.GCODE_UNSUPPORTED_COMMAND
            if letter == "F":
                block.f = value
            elif letter in "IJK":
                block.ijk["IJK".index(letter)] = value
                ijk_words |= 1 << "IJK".index(letter)
            elif letter == "L":
                block.l = int_value
            elif letter == "N":
                block.n = int_value
            elif letter == "P":
                block.p = value
            elif letter == "R":
                block.r = value
            elif letter == "S":
                block.s = value
            elif letter == "T":
                if value > MAX_TOOL_NUMBER:
                    return Status.GCODE_MAX_VALUE_EXCEEDED
                block.t = int_value
            else:
                a = AXES.index(letter)
                block.xyz[a] = value
                axis_words |= 1 << a
            if value_words & (1 << k):
                return Status.GCODE_WORD_REPEATED
            if letter in "FNPTS" and value < 0.0:
                return Status.NEGATIVE_VALUE
            value_words |= 1 << k

    # -- STEP 3: check the block, convert to machine mm
    if axis_words and not axis_command:
        axis_command = AXIS_COMMAND_MOTION_MODE
    if value_words & W_N and block.n > MAX_LINE_NUMBER:
        return Status.GCODE_INVALID_LINE_NUMBER
    m = block.modal
    if jog:
        if not value_words & W_F:
            return Status.GCODE_UNDEFINED_FEED_RATE
        if m.units == 20:
            block.f *= MM_PER_INCH
    elif m.feed_mode == 93:
        if axis_command == AXIS_COMMAND_MOTION_MODE and m.motion not in (MOTION_NONE, MOTION_SEEK):
            if not value_words & W_F:
                return Status.GCODE_UNDEFINED_FEED_RATE
    elif gc.modal.feed_mode == 94:
        if value_words & W_F:
            if m.units == 20:
                block.f *= MM_PER_INCH
        else:
            block.f = gc.feed_rate
    if not value_words & W_S:
        block.s = gc.spindle_speed
    if block.non_modal == NON_MODAL_DWELL:
        if not value_words & W_P:
            return Status.GCODE_VALUE_WORD_MISSING
        value_words &= ~W_P
    axis_0, axis_1, axis_linear = {17: (0, 1, 2), 18: (2, 0, 1), 19: (1, 2, 0)}[m.plane]
    if m.units == 20:
        for a in range(N_AXIS):
            if axis_words & (1 << a):
                block.xyz[a] *= MM_PER_INCH
    if axis_command == AXIS_COMMAND_TOOL_LENGTH_OFFSET and m.tool_length_dynamic:
        if axis_words != 1 << TOOL_LENGTH_OFFSET_AXIS:
            return Status.GCODE_G43_DYNAMIC_AXIS_ERROR
    block_coord_system = list(gc.coord_system)
    if command_words & (1 << G12_COORD) and gc.modal.coord_select != m.coord_select:
        block_coord_system = list(gc.coord_data[m.coord_select])
    coord_select = 0
    nm = block.non_modal
    if nm == NON_MODAL_SET_COORDINATE_DATA:
        if not axis_words:
            return Status.GCODE_NO_AXIS_WORDS
        if not value_words & (W_P | W_L):
            return Status.GCODE_VALUE_WORD_MISSING
        coord_select = int(block.p)
        if coord_select > N_COORDINATE_SYSTEM:
            return Status.GCODE_UNSUPPORTED_COORD_SYS
        if block.l != 20:
            if block.l != 2 or value_words & W_R:
                return Status.GCODE_UNSUPPORTED_COMMAND
        value_words &= ~(W_L | W_P)
        coord_select = coord_select - 1 if coord_select > 0 else m.coord_select
        block.ijk = list(gc.coord_data[coord_select])
        for a in range(N_AXIS):
            if axis_words & (1 << a):
                if block.l == 20:
                    block.ijk[a] = gc.position[a] - gc.coord_offset[a] - block.xyz[a]
                    if a == TOOL_LENGTH_OFFSET_AXIS:
                        block.ijk[a] -= gc.tool_length_offset
                else:
                    block.ijk[a] = block.xyz[a]
    elif nm == NON_MODAL_SET_COORDINATE_OFFSET:
        if not axis_words:
            return Status.GCODE_NO_AXIS_WORDS
        for a in range(N_AXIS):
            if axis_words & (1 << a):
                block.xyz[a] = gc.position[a] - block_coord_system[a] - block.xyz[a]
                if a == TOOL_LENGTH_OFFSET_AXIS:
                    block.xyz[a] -= gc.tool_length_offset
            else:
                block.xyz[a] = gc.coord_offset[a]
    else:
        if axis_command != AXIS_COMMAND_TOOL_LENGTH_OFFSET and axis_words:
            for a in range(N_AXIS):
                if not axis_words & (1 << a):
                    block.xyz[a] = gc.position[a]
                elif nm != NON_MODAL_ABSOLUTE_OVERRIDE:
                    if m.distance == 90:
                        block.xyz[a] += block_coord_system[a] + gc.coord_offset[a]
                        if a == TOOL_LENGTH_OFFSET_AXIS:
                            block.xyz[a] += gc.tool_length_offset
                    else:
                        block.xyz[a] += gc.position[a]
        if nm in (NON_MODAL_GO_HOME_0, NON_MODAL_GO_HOME_1):
            block.ijk = list(gc.coord_data[SETTING_INDEX_G28 if nm == NON_MODAL_GO_HOME_0
                                           else SETTING_INDEX_G30])
            if axis_words:
                for a in range(N_AXIS):
                    if not axis_words & (1 << a):
                        block.ijk[a] = gc.position[a]
            else:
                axis_command = AXIS_COMMAND_NONE
        elif nm == NON_MODAL_ABSOLUTE_OVERRIDE:
            if m.motion not in (MOTION_SEEK, MOTION_LINEAR):
                return Status.GCODE_G53_INVALID_MOTION_MODE
    if m.motion == MOTION_NONE:
        if axis_words:
            return Status.GCODE_AXIS_WORDS_EXIST
    elif axis_command == AXIS_COMMAND_MOTION_MODE:
        if m.motion == MOTION_SEEK:
            if not axis_words:
                axis_command = AXIS_COMMAND_NONE
        else:
            if block.f == 0.0:
                return Status.GCODE_UNDEFINED_FEED_RATE
            if m.motion == MOTION_LINEAR:
                if not axis_words:
                    axis_command = AXIS_COMMAND_NONE
            elif m.motion in (MOTION_CW_ARC, MOTION_CCW_ARC):
                arc_clockwise = m.motion == MOTION_CW_ARC
                code = _check_arc(gc, block, m, axis_words, ijk_words, value_words, axis_0, axis_1)
                if code:
                    return code
                value_words &= ~(W_R | W_I | W_J | W_K)
            else:                                       # G38.x
                probe_no_error = m.motion in (MOTION_PROBE_TOWARD_NO_ERROR, MOTION_PROBE_AWAY_NO_ERROR)
                probe_away = m.motion in (MOTION_PROBE_AWAY, MOTION_PROBE_AWAY_NO_ERROR)
                if not axis_words:
                    return Status.GCODE_NO_AXIS_WORDS
                if block.xyz == gc.position:
                    return Status.GCODE_INVALID_TARGET
    if jog:
        value_words &= ~(W_N | W_F)
    else:
        value_words &= ~(W_N | W_F | W_S | W_T)
    if axis_command:
        value_words &= ~(W_X | W_Y | W_Z)
    if value_words:
        return Status.GCODE_UNUSED_WORDS

    # -- STEP 4: execute, in the order of execution
    if jog:
        if command_words & ~_JOG_GROUPS:
            return Status.INVALID_JOG_COMMAND
        if nm not in (NON_MODAL_ABSOLUTE_OVERRIDE, 0):
            return Status.INVALID_JOG_COMMAND
        return (yield from motion.jog_execute(g, block.xyz, block.f))
    gc.line_number = block.n
    gc.modal.feed_mode = m.feed_mode
    gc.feed_rate = block.f
    if gc.spindle_speed != block.s:
        if gc.modal.spindle != 5:
            yield from motion.accessory_sync(g)
        gc.spindle_speed = block.s
    gc.tool = block.t
    if gc.modal.spindle != m.spindle:
        yield from motion.accessory_sync(g)
        gc.modal.spindle = m.spindle
        if not g.in_check_mode():
            g.spindle_output(gc.modal.spindle, gc.modal.coolant_flood)
    if gc.modal.coolant_flood != m.coolant_flood:
        yield from motion.accessory_sync(g)
        gc.modal.coolant_flood = m.coolant_flood
        if not g.in_check_mode():
            g.spindle_output(gc.modal.spindle, gc.modal.coolant_flood)
    if nm == NON_MODAL_DWELL:
        yield from motion.dwell(g, block.p)
    gc.modal.plane = m.plane
    gc.modal.units = m.units
    if axis_command == AXIS_COMMAND_TOOL_LENGTH_OFFSET:
        gc.modal.tool_length_dynamic = m.tool_length_dynamic
        tlo = block.xyz[TOOL_LENGTH_OFFSET_AXIS] if m.tool_length_dynamic else 0.0
        if gc.tool_length_offset != tlo:
            gc.tool_length_offset = tlo
            yield from motion.wco_change(g)
    if gc.modal.coord_select != m.coord_select:
        gc.modal.coord_select = m.coord_select
        gc.coord_system = block_coord_system
        yield from motion.wco_change(g)
    gc.modal.distance = m.distance
    if nm == NON_MODAL_SET_COORDINATE_DATA:
        yield from motion.eeprom_write(g)
        gc.coord_data[coord_select] = list(block.ijk)
        if gc.modal.coord_select == coord_select:
            gc.coord_system = list(block.ijk)
            yield from motion.wco_change(g)
    elif nm in (NON_MODAL_GO_HOME_0, NON_MODAL_GO_HOME_1):
        if axis_command and not (yield from motion.line(g, block.xyz, feed=None)):
            return None
        if not (yield from motion.line(g, block.ijk, feed=None)):
            return None
        gc.position = list(block.ijk)
    elif nm in (NON_MODAL_SET_HOME_0, NON_MODAL_SET_HOME_1):
        yield from motion.eeprom_write(g)
        gc.coord_data[SETTING_INDEX_G28 if nm == NON_MODAL_SET_HOME_0 else SETTING_INDEX_G30] = \
            list(gc.position)
    elif nm == NON_MODAL_SET_COORDINATE_OFFSET:
        gc.coord_offset = list(block.xyz)
        yield from motion.wco_change(g)
    elif nm == NON_MODAL_RESET_COORDINATE_OFFSET:
        gc.coord_offset = [0.0] * N_AXIS
        yield from motion.wco_change(g)
    gc.modal.motion = m.motion
    if m.motion != MOTION_NONE and axis_command == AXIS_COMMAND_MOTION_MODE:
        feed = None if m.motion == MOTION_SEEK else block.f
        inverse = m.feed_mode == 93
        if m.motion in (MOTION_SEEK, MOTION_LINEAR):
            ok = yield from motion.line(g, block.xyz, feed=feed, inverse_time=inverse)
        elif m.motion in (MOTION_CW_ARC, MOTION_CCW_ARC):
            ok = yield from motion.arc(g, block.xyz, gc.position, block.ijk, block.r,
                                       (axis_0, axis_1, axis_linear), clockwise=arc_clockwise,
                                       feed=block.f, inverse_time=inverse)
        else:
            ok = yield from motion.probe_cycle(g, block.xyz, feed=block.f, inverse_time=inverse,
                                               away=probe_away, no_error=probe_no_error)
        if ok is None:
            return None
        if ok is not motion.KEEP_POSITION:
            gc.position = list(block.xyz) if ok is True else g.mpos()
    gc.modal.program_flow = m.program_flow
    if m.program_flow:
        if not (yield from motion.buffer_synchronize(g)):
            return None
        if m.program_flow == PROGRAM_FLOW_PAUSED:
            g.program_pause()
            yield g.not_suspended
        else:
            _program_end(g)
        gc.modal.program_flow = PROGRAM_FLOW_RUNNING
    return Status.OK


def _check_arc(gc, block, m, axis_words, ijk_words, value_words, axis_0, axis_1):
    """STEP 3 for G2/G3: the centre from R or IJK, checked as GRBL does."""
    if not axis_words:
        return Status.GCODE_NO_AXIS_WORDS
    if not axis_words & ((1 << axis_0) | (1 << axis_1)):
        return Status.GCODE_NO_AXIS_WORDS_IN_PLANE
    x = block.xyz[axis_0] - gc.position[axis_0]
    y = block.xyz[axis_1] - gc.position[axis_1]
    if value_words & W_R:
        if block.xyz == gc.position:
            return Status.GCODE_INVALID_TARGET
        if m.units == 20:
            block.r *= MM_PER_INCH
        h = 4.0 * block.r * block.r - x * x - y * y
        if h < 0:
            return Status.GCODE_ARC_RADIUS_ERROR
        h = -math.sqrt(h) / math.hypot(x, y)
        if m.motion == MOTION_CCW_ARC:
            h = -h
        if block.r < 0:
            h = -h
            block.r = -block.r
        block.ijk[axis_0] = 0.5 * (x - y * h)
        block.ijk[axis_1] = 0.5 * (y + x * h)
    else:
        if not ijk_words & ((1 << axis_0) | (1 << axis_1)):
            return Status.GCODE_NO_OFFSETS_IN_PLANE
        if m.units == 20:
            block.ijk = [v * MM_PER_INCH if ijk_words & (1 << a) else v
                         for a, v in enumerate(block.ijk)]
        x -= block.ijk[axis_0]
        y -= block.ijk[axis_1]
        target_r = math.hypot(x, y)
        block.r = math.hypot(block.ijk[axis_0], block.ijk[axis_1])
        delta_r = abs(target_r - block.r)
        if delta_r > 0.005:
            if delta_r > 0.5 or delta_r > 0.001 * block.r:
                return Status.GCODE_INVALID_TARGET
    return 0


def _program_end(g) -> None:
    """M2 / M30: the modes a program starts with, spindle and coolant off, overrides 100 %."""
    gc = g.gc
    m = gc.modal
    m.motion = MOTION_LINEAR
    m.plane = 17
    m.distance = 90
    m.feed_mode = 94
    m.coord_select = 0
    m.spindle = 5
    m.coolant_flood = False
    g.restore_overrides()
    if not g.in_check_mode():
        gc.coord_system = list(gc.coord_data[0])
        g.report_wco_counter = 0
        g.spindle_output(5, False)
    g.say_msg("Pgm End")
