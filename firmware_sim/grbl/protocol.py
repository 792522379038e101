"""Serial receive and line assembly (``serial.c``, ``protocol.c``, ``nuts_bolts.c``).

Realtime bytes are picked out of the stream as they arrive (serial.c's RX
interrupt) and never reach the line buffer; extended-ASCII bytes GRBL does not
know are thrown away. Everything else goes into the 128-byte RX buffer (bytes
beyond it are lost), from which the main loop assembles lines: whitespace and
control characters dropped, ``(...)`` and ``;...`` comments dropped, letters
upper-cased, at most LINE_BUFFER_SIZE - 1 = 79 characters (the 80th sets the
overflow flag: ``error:11``). ``\\r`` and ``\\n`` each end a line.
"""

from __future__ import annotations

import re

from .config import (DEFAULT_FEED_OVERRIDE, DEFAULT_RAPID_OVERRIDE, DEFAULT_SPINDLE_SPEED_OVERRIDE,
                     FEED_OVERRIDE_COARSE_INCREMENT, FEED_OVERRIDE_FINE_INCREMENT, LINE_BUFFER_SIZE,
                     MAX_FEED_RATE_OVERRIDE, MAX_SPINDLE_SPEED_OVERRIDE, MIN_FEED_RATE_OVERRIDE,
                     MIN_SPINDLE_SPEED_OVERRIDE, RAPID_OVERRIDE_LOW, RAPID_OVERRIDE_MEDIUM,
                     SPINDLE_OVERRIDE_COARSE_INCREMENT, SPINDLE_OVERRIDE_FINE_INCREMENT)

# realtime commands (config.h CMD_*)
CMD_RESET = 0x18
CMD_STATUS_REPORT = 0x3F      # '?'
CMD_CYCLE_START = 0x7E        # '~'
CMD_FEED_HOLD = 0x21          # '!'
CMD_SAFETY_DOOR = 0x84
CMD_JOG_CANCEL = 0x85
CMD_FEED_OVR_RESET = 0x90
CMD_FEED_OVR_COARSE_PLUS = 0x91
CMD_FEED_OVR_COARSE_MINUS = 0x92
CMD_FEED_OVR_FINE_PLUS = 0x93
CMD_FEED_OVR_FINE_MINUS = 0x94
CMD_RAPID_OVR_RESET = 0x95
CMD_RAPID_OVR_MEDIUM = 0x96
CMD_RAPID_OVR_LOW = 0x97
CMD_SPINDLE_OVR_RESET = 0x99
CMD_SPINDLE_OVR_COARSE_PLUS = 0x9A
CMD_SPINDLE_OVR_COARSE_MINUS = 0x9B
CMD_SPINDLE_OVR_FINE_PLUS = 0x9C
CMD_SPINDLE_OVR_FINE_MINUS = 0x9D
CMD_SPINDLE_OVR_STOP = 0x9E
CMD_COOLANT_FLOOD_OVR_TOGGLE = 0xA0
CMD_COOLANT_MIST_OVR_TOGGLE = 0xA1   # only with ENABLE_M7

#: override byte -> (the sys field it changes, step, or the value it sets); serial.c's table
OVERRIDE_BYTES = {
    CMD_FEED_OVR_RESET: ("f_override", 0, DEFAULT_FEED_OVERRIDE),
    CMD_FEED_OVR_COARSE_PLUS: ("f_override", FEED_OVERRIDE_COARSE_INCREMENT, None),
    CMD_FEED_OVR_COARSE_MINUS: ("f_override", -FEED_OVERRIDE_COARSE_INCREMENT, None),
    CMD_FEED_OVR_FINE_PLUS: ("f_override", FEED_OVERRIDE_FINE_INCREMENT, None),
    CMD_FEED_OVR_FINE_MINUS: ("f_override", -FEED_OVERRIDE_FINE_INCREMENT, None),
    CMD_RAPID_OVR_RESET: ("r_override", 0, DEFAULT_RAPID_OVERRIDE),
    CMD_RAPID_OVR_MEDIUM: ("r_override", 0, RAPID_OVERRIDE_MEDIUM),
    CMD_RAPID_OVR_LOW: ("r_override", 0, RAPID_OVERRIDE_LOW),
    CMD_SPINDLE_OVR_RESET: ("spindle_override", 0, DEFAULT_SPINDLE_SPEED_OVERRIDE),
    CMD_SPINDLE_OVR_COARSE_PLUS: ("spindle_override", SPINDLE_OVERRIDE_COARSE_INCREMENT, None),
    CMD_SPINDLE_OVR_COARSE_MINUS: ("spindle_override", -SPINDLE_OVERRIDE_COARSE_INCREMENT, None),
    CMD_SPINDLE_OVR_FINE_PLUS: ("spindle_override", SPINDLE_OVERRIDE_FINE_INCREMENT, None),
    CMD_SPINDLE_OVR_FINE_MINUS: ("spindle_override", -SPINDLE_OVERRIDE_FINE_INCREMENT, None),
}
OVERRIDE_LIMITS = {
    "f_override": (MIN_FEED_RATE_OVERRIDE, MAX_FEED_RATE_OVERRIDE),
    "r_override": (RAPID_OVERRIDE_LOW, DEFAULT_RAPID_OVERRIDE),
    "spindle_override": (MIN_SPINDLE_SPEED_OVERRIDE, MAX_SPINDLE_SPEED_OVERRIDE),
}

REALTIME = re.compile(rb"[?!~\x18\x80-\xff]")
EOL = re.compile(rb"[\r\n]")
MAX_LINE = LINE_BUFFER_SIZE - 1     # characters a line may hold


_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)")


def read_float(s: str, i: int) -> tuple[float, int] | None:
    """nuts_bolts read_float at ``s[i:]``: optional sign, digits with at most one '.'.
    Returns (value, index after it), or None when no digit was read."""
    m = _NUMBER.match(s, i)
    if m is None:
        return None
    return float(m.group()), m.end()


_DROPPED = bytes(range(0x21)) + b"/"     # whitespace, control characters, block delete


class LineAssembler:
    """protocol_main_loop's character filter: bytes in, one line at a time out."""

    __slots__ = ("buf", "overflow", "paren", "semicolon")

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.buf = bytearray()
        self.overflow = False
        self.paren = False
        self.semicolon = False

    def push(self, data: bytes) -> None:
        """Take the bytes of a line (no end-of-line among them)."""
        if not (self.overflow or self.paren or self.semicolon) and b"(" not in data \
                and b";" not in data:
            kept = data.translate(None, _DROPPED).upper()    # the common case, at C speed
            room = MAX_LINE - len(self.buf)
            if len(kept) > room:
                self.buf += kept[:room]
                self.overflow = True
            else:
                self.buf += kept
            return
        buf = self.buf
        for b in data:
            if self.overflow or self.paren or self.semicolon:
                if b == 0x29 and self.paren:              # ')' ends a (comment)
                    self.paren = False
                continue
            if b <= 0x20 or b == 0x2F:
                continue
            if b == 0x28:
                self.paren = True
            elif b == 0x3B:
                self.semicolon = True
            elif len(buf) >= MAX_LINE:
                self.overflow = True
            elif 0x61 <= b <= 0x7A:
                buf.append(b - 0x20)
            else:
                buf.append(b)

    def take(self) -> tuple[str, bool]:
        """End of line: (the line, overflowed), and start the next."""
        line, over = self.buf.decode("latin-1"), self.overflow
        self.reset()
        return line, over
