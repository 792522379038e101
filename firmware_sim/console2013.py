"""The Droplet console exactly as cu-droplet commit 264557f (2013-09-26) behaves.

Source: ``DropletHardware/`` at 264557f. What this module reproduces, and where:

- pc_com.c ``handle_serial_input`` (the RX interrupt): a stored character is
  echoed; ``\\r`` or ``\\n`` prints ``\\r\\n`` and hands the line over (so
  ``\\r\\n`` is two lines, the second empty); backspace prints ``\\b \\b``; ESC
  swallows the next byte, ``ESC [`` the one after too (``ESC [ A`` recalls the
  previous line from the buffer); with 32 characters stored the next one prints
  the overflow error and the buffer restarts.
- serial_handler.c ``handle_serial_command`` (still inside the interrupt): a
  command arriving less than 5 RTC ticks after the previous accepted one is
  ignored (empty lines count); the command set and their prints; ``rnb_c``
  takes ``atoi`` of its argument (none: 0) and schedules the measurement 5
  ticks later (its job starts at the command and waits those ticks first).
- pc_com.c ``pc_com_putchar``: output leaves at 115200 baud; what is printed
  at one moment is on the wire as one chunk once its last byte is sent.
- Range_Algorithms.c ``collect_rnb_data`` / ``use_rnb_data`` and main.c: the
  measurement, its diagnostics (alpha/beta out of range, EC, ``Unexpected
  power``, ``Not ok to send``, ``Gave up``) and the result line with ``ID-> 0``
  and avr-libc ``%f``; IRcom.c's ``#ERRn#`` and busy prints; ``Initialized.``
  at boot. Timing: firmware_sim.timing2013.

The rates of the IR events the source cannot know (stray bytes, busy channels,
other robots' messages) are world keys (``[droplet]``, docs/world.md).
docs/protocol.md lists what still differs from the source.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Generator

import numpy as np

from . import rnb2013, sensing
from . import timing2013 as T
from .droplet import DropletPair, Measurement
from .jobs import Job

__all__ = ["Droplet2013", "avr_f", "BUFFER_SIZE", "OVERFLOW_MESSAGE", "COMMANDS", "BOOT_S", "NOT_OK"]

BUFFER_SIZE = 32   # pc_com.h
OVERFLOW_MESSAGE = b"\r\nERROR: Serial input buffer capacity of 32 characters exceeded.\r\n"
NOT_OK = "ERROR: RNB request failed. Not ok to send."   # Range_Algorithms.c:62, no line end
COMMANDS = ("set_led", "cmd", "walk", "set_motor", "print_motor_settings", "write_motor_settings",
            "ir_test", "tasks", "rnb_b", "rnb_t", "rnb_r", "rnb_c", "time", "data", "toggle")
BOOT_S = T.ticks(9 * 100)   # init_all_systems: nine delay_ms(100) LED steps, then "Initialized."
_DIRECTIONS = ("N", "NE", "SE", "S", "SW", "NW", "CW", "CCW")
_FLOAT_DIGITS = 8           # avr-libc vfprintf %f: __ftoa_engine with prec 7 (8 significant digits)


def avr_f(x: float) -> str:
    """avr-libc ``printf("%f", x)`` of a float (the AVR's double is 32-bit).

    At most 8 significant digits, the rest printed as 0; 6 decimals; ``nan``
    without a sign; ``inf`` / ``-inf``; a negative value that rounds to zero
    keeps its sign (``-0.000000``).
    """
    v = float(np.float32(x))
    if v != v:
        return "nan"
    if abs(v) >= 10.0 and not math.isinf(v):     # 8 significant digits bind before 6 decimals
        v = float("%.*e" % (_FLOAT_DIGITS - 1, v))
    return "%.6f" % v


def _atoi(text: str) -> int:
    """C atoi: optional spaces and sign, then digits; 0 if none (no overflow check)."""
    t = text.lstrip(" \t\n\v\f\r")
    sign = 1
    if t[:1] in ("+", "-"):
        sign = -1 if t[0] == "-" else 1
        t = t[1:]
    digits = ""
    for c in t:
        if not c.isdigit() or not c.isascii():
            break
        digits += c
    return sign * int(digits) if digits else 0


def _int8(v: int) -> int:
    v &= 0xFF
    return v - 256 if v > 127 else v


class Droplet2013(DropletPair):
    """The 264557f console (see the module docstring); `last` and `clock` as DropletPair."""

    gap_sensitive = True   # the 5-tick rule

    def reset(self) -> None:
        """Power-on: buffers empty, clock 0; ``Initialized.`` after the boot LED show."""
        super().reset()
        self._buf = bytearray(BUFFER_SIZE + 1)   # serial_in_buffer (+ the NUL written past it)
        self._index = 0
        self._escaped = False
        self._escaped_arrow = False
        self._last_cmd_tick = 0                  # last_serial_command_time, set in init
        self._tasks: deque[Job] = deque()
        self._booted = False
        self.motor = [[0] * 8 for _ in range(3)]
        self.ignored = 0                          # commands dropped by the 5-tick rule
        self._txq: list[list] = []    # [time the last byte is sent, bytes, time printed]
        self.runner.start(self._boot(), self._now)

    def _boot(self) -> Job:
        yield BOOT_S
        self._booted = True
        self._out += b"Initialized.\r\n"

    def _next_job(self) -> Job | None:
        return self._tasks.popleft() if self._tasks else None

    # -- the console UART: output takes its time ----------------------------------

    def _queue_out(self) -> None:
        """What was printed just now goes on the wire after what is being sent, and before a
        print reserved for later (`_reserve`), which moves back by as long as this takes."""
        if self._out:
            self._schedule_tx(self._now, bytes(self._out))
            self._out.clear()

    def _reserve(self, start: float, text: bytes) -> float:
        """Put `text`, printed at `start` (>= now), on the wire; returns when it is all sent."""
        return self._schedule_tx(start, text)

    def _schedule_tx(self, start: float, data: bytes) -> float:
        q = self._txq            # entries [ready, data, start], in order of start
        k = len(q)
        while k > 0 and q[k - 1][2] > start:
            k -= 1
        ready = max(start, q[k - 1][0] if k else start) + T.console_s(len(data))
        q.insert(k, [ready, data, start])
        for i in range(k + 1, len(q)):           # later prints wait for this one
            q[i][0] = max(q[i][2], q[i - 1][0]) + T.console_s(len(q[i][1]))
        return ready

    def _sent(self) -> bytes:
        out = bytearray()
        while self._txq and self._txq[0][0] <= self._now + 1e-12:
            out += self._txq.pop(0)[1]
        return bytes(out)

    def advance(self, dt: float) -> bytes:
        """Let dt virtual seconds pass; returns the characters fully sent meanwhile."""
        if dt < 0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        target = self._now + dt
        runner = self.runner
        out = bytearray()
        while True:
            job = runner.due if runner.job is not None else math.inf
            tx = self._txq[0][0] if self._txq else math.inf
            t = min(job, tx)
            if t > target + 1e-12:
                break
            self._now = max(self._now, t)
            if job <= tx:
                runner.poll(self._now)
                self._queue_out()
            out += self._sent()
        self._now = max(self._now, target)
        return bytes(out + self._sent())

    def next_event(self) -> float | None:
        """Virtual seconds until the next step or the next chunk is sent; None when idle."""
        ts = [t for t in ((self.runner.due if self.runner.job is not None else None),
                          (self._txq[0][0] if self._txq else None)) if t is not None]
        return max(0.0, min(ts) - self._now) if ts else None

    def _emit(self, text: str) -> None:
        self._out += text.encode("latin-1")

    # -- the RX interrupt (pc_com.c) -------------------------------------------

    def feed(self, data: bytes) -> bytes:
        """Console input, byte by byte as handle_serial_input sees it; returns what it prints."""
        if not self._booted:
            return b""          # interrupts are off until init_all_systems ends
        if self._out:
            self._queue_out()
        for byte in bytes(data):
            if self._escaped_arrow:
                if byte == 65:
                    self._up_arrow()
                self._escaped_arrow = False
            elif self._escaped:
                self._escaped_arrow = byte == 91
                self._escaped = False
            elif byte in (0x0D, 0x0A):
                self._out += b"\r\n"
                self._buf[self._index] = 0
                self._command2013(bytes(self._buf[:self._index]))
                self._index = 0
            elif byte == 0x08:
                if self._index > 0:
                    self._index -= 1
                self._out += b"\b \b"
            elif byte == 27:
                self._escaped = True
            elif self._index == BUFFER_SIZE:
                self._out += OVERFLOW_MESSAGE
                self._index = 0
            else:
                self._buf[self._index] = byte
                self._index += 1
                self._out.append(byte)
        self._queue_out()
        return self._sent()

    def _up_arrow(self) -> None:
        """handle_up_arrow: print the old buffer from the cursor to its NUL, cursor there."""
        i = self._index
        while i < BUFFER_SIZE and self._buf[i] != 0:
            self._out.append(self._buf[i])
            i += 1
        self._index = i

    # -- handle_serial_command (serial_handler.c) -------------------------------

    def _tick(self) -> int:
        return int(self._now * T.RTC_HZ + 1e-9) & 0xFFFFFFFF

    def gap_open(self) -> bool:
        """Whether a command arriving now would be ignored: fewer than 5 ticks since the last
        accepted one."""
        return (self._tick() - self._last_cmd_tick) & 0xFFFFFFFF < T.COMMAND_GAP_TICKS

    def _command2013(self, line: bytes) -> None:
        tick = self._tick()
        if (tick - self._last_cmd_tick) & 0xFFFFFFFF < T.COMMAND_GAP_TICKS:
            self.ignored += 1
            return
        self._last_cmd_tick = tick
        text = line.split(b"\0", 1)[0].decode("latin-1")
        if not text:
            return
        word, sep, args = text.partition(" ")
        handler = self._HANDLERS.get(word)
        if handler is None:
            self._emit(f"\tCommand ( {word} ) not recognized.\r\n")
            return
        handler(self, args)

    def _run(self, job: Job) -> None:
        """Start `job` now, or after the running one (see docs/protocol.md: the firmware nests)."""
        if self.runner.job is None:
            self.runner.start(job, self._now)
        else:
            self._tasks.append(job)

    def _cmd_rnb_c(self, args: str) -> None:
        self._run(self._collect2013(_atoi(args) & 0xFF))

    def _cmd_rnb_b(self, args: str) -> None:
        def broadcast() -> Job:     # 5 ticks, then broadcast_rnb_data: "rnb_r", a blast at 257
            yield T.ticks(T.SCHEDULE_TICKS) + T.packet_s(5) + T.readings_s(self.world.platform.n)
        self._run(broadcast())

    def _cmd_rnb_t(self, args: str) -> None:
        def blast() -> Job:          # IR_range_blast(args[0] + 2), at once
            yield T.readings_s(self.world.platform.n)
        self._run(blast())

    def _cmd_rnb_r(self, args: str) -> None:
        def receive() -> Job:        # receive_rnb_data: readings, baseline, use_rnb_data(0) in 10
            self._rekey()
            m, _ = sensing.measure_matrix(self.world, self.rng, None, None)
            yield T.readings_s(self.world.platform.n) + T.baseline_s(self.world.platform.n) \
                + T.ticks(10)
            self._use_rnb_data(m, 0)
        self._run(receive())

    def _cmd_time(self, args: str) -> None:
        self._emit("| " + "0 | " * 20 + "\r\n")

    def _cmd_quiet(self, args: str) -> None:
        """data, toggle, cmd, write_motor_settings: nothing printed."""

    def _cmd_tasks(self, args: str) -> None:
        running = int(self.runner.busy)
        self._emit(f"\r\n{running + len(self._tasks)} tasks, {running} executing:\r\n")

    def _cmd_print_motor_settings(self, args: str) -> None:
        self._emit("Motor Settings\r\n")
        for d, name in enumerate(_DIRECTIONS):
            m = [self.motor[k][d] for k in range(3)]
            self._emit(f"\t{name}\tm1 {m[0]}\tm2 {m[1]}\tm3 {m[2]}\r\n")

    @staticmethod
    def _direction(token: str) -> int | None:
        c, c1 = token[:1], token[1:2]
        if c in "01234567" and c:
            return int(c)
        if c == "N":
            return {"E": 1, "W": 5}.get(c1, 0)
        if c == "S":
            return {"E": 2, "W": 4}.get(c1, 3)
        if c == "C":
            return 6 if c1 == "W" else 7
        return None

    def _cmd_set_motor(self, args: str) -> None:
        tok = args.split(" ")
        tok = [t for t in tok if t] or [""]
        direction = self._direction(tok[0])
        m = [_int8(_atoi(tok[k])) if k < len(tok) else 0 for k in (1, 2, 3)]
        shown = 0 if direction is None else direction
        self._emit(f"Got set_motor command: direction is {shown}, settings are "
                   f"{m[0]} {m[1]} {m[2]}\r\n")
        for k in range(3):
            self.motor[k][shown] = m[k]
        if direction is None:
            self._emit(f"\tGot command set_motor, but arguments ({tok[0]}) were invalid. "
                       "Format should be:\r\n\tset_motor direction m1 m2 m3\r\n"
                       "\twhere direction is 1-8 or one of N NE SE S SW NW or CW or CCW\r\n"
                       "\tand m1, m2, and m3 are ints between -100 and 100 specifying duty "
                       "cycle percentage\r\n")

    def _cmd_walk(self, args: str) -> None:
        tok = [t for t in args.split(" ") if t] or [""]
        direction = self._direction(tok[0])
        steps = _atoi(tok[1]) & 0xFF if len(tok) > 1 else 0
        if direction is not None and steps >= 1:
            self._emit(f"Moving... walk direction {direction}, num_steps {steps}\r\n")
        else:
            self._emit(f"\tGot command walk, but arguments ({tok[0]}) were invalid. Format should "
                       "be:\r\n\t Direction (1-6), followed by number of steps (uint8_t).\r\n")

    def _cmd_set_led(self, args: str) -> None:
        tok = [t for t in args.split(" ") if t]
        colors = tok[0] if tok else ""
        if colors == "hsv":
            self._emit("This is currently unimplemented.\r\n")
            return
        ok = bool(colors) and all(c in "rgb" for c in colors)
        if not ok:
            self._emit(f"\tGot command set_led, but arguments ({colors}) were invalid. Format "
                       "should be:\r\n\t Letters r,g,b, in any order, followed by values 0-255, "
                       "in same \r\n\t order, indicating the brightness of the associated LEDs. "
                       "Example: \r\n\t \"set_led bgr 5 30 0\" gives a bluish green.\r\n")

    def _cmd_ir_test(self, args: str) -> None:
        t = args.lstrip()
        if not t[:1].isdigit():
            self._emit(f"\tGot command ir_test, but arguments ( {args} ) were invalid. Should just "
                       "be an unsigned int.\r\n")
            return
        chan = _atoi(t) & 0xFF
        self._emit(f"\tTesting channel {chan}.\r\n" if chan <= 5 else "\tTesting broadcast.\r\n")

    _HANDLERS = {
        "set_led": _cmd_set_led, "cmd": _cmd_quiet, "walk": _cmd_walk, "set_motor": _cmd_set_motor,
        "print_motor_settings": _cmd_print_motor_settings, "write_motor_settings": _cmd_quiet,
        "ir_test": _cmd_ir_test, "tasks": _cmd_tasks, "rnb_b": _cmd_rnb_b, "rnb_t": _cmd_rnb_t,
        "rnb_r": _cmd_rnb_r, "rnb_c": _cmd_rnb_c, "time": _cmd_time, "data": _cmd_quiet,
        "toggle": _cmd_quiet,
    }

    # -- collect_rnb_data (Range_Algorithms.c) ----------------------------------

    def _collect2013(self, power: int) -> Generator[float, None, None]:
        """One rnb_c from its arrival: the 5-tick scheduling, delay_ms(100), the baseline, up to
        5 tries 1000 ticks apart, then use_rnb_data. Delays with nothing to show in between
        are one step (a first-try measurement is two events: the readings, the result)."""
        self._rekey()
        w, d = self.world, self.world.droplet
        n = w.platform.n
        table = self._tx_table_power(power)
        baseline = None
        wait = T.lead_s(n)                     # then OK_to_send, the request, the readings
        m = truth = pose = None
        for attempt in range(1, T.MAX_TRIES + 1):
            stuck = d.rx_stuck and self.rng.random() < d.rx_stuck
            busy = d.tx_busy and self.rng.random() < d.tx_busy
            if stuck or busy:
                yield wait
                wait = 0.0
            if stuck:                          # OK_to_send resets the receiver by count
                yield T.RX_BUSY_POLLS * T.RX_BUSY_POLL_S
                self._emit("IR fixed busy !!! (probably bad)\r\n")
            if busy:                           # OK_to_send returns 0
                self._emit(f"IR busy: {int(self.rng.integers(0, n))} TX\r\n{NOT_OK}")
                return
            unheard = self.rng.random() < w.ir.loss or table is None
            yield wait + T.packet_s() + T.ticks(T.POST_BROADCAST_DELAY + T.TIME_FOR_SET_IR_POWERS)
            pose = tuple(float(x) for x in self.pose())
            truth = None if unheard else self._truth(pose, table)
            m, baseline = sensing.measure_matrix(w, self.rng, truth, baseline)
            if d.ir_glitch and self.rng.random() < d.ir_glitch:   # IRcom.c:557-603
                self._emit(f"#ERR{int(self.rng.integers(1, 4))}#")
                self._queue_out()
            rest = T.readings_s(n) - T.ticks(T.POST_BROADCAST_DELAY + T.TIME_FOR_SET_IR_POWERS)
            if sensing.heard(m):       # pack_measurements_into_matrix: max entry >= 7
                # what use_rnb_data and main.c will print once the readings end, put on the
                # wire now (one event fewer: the job ends when its last byte is sent)
                start = self._now + rest
                self.last = Measurement(pose, power, truth, m, attempt, True, unheard, start)
                ready = self._reserve(start, self._result_text(m, power))
                yield ready - self._now
                return
            yield rest
            wait = T.ticks(T.RETRY_DELAY_TICKS)
        self.last = Measurement(pose, power, truth, m, T.MAX_TRIES, False, False, self._now)
        self._emit("ERROR: Gave up hearing from other droplet.\r\n")

    def _use_rnb_data(self, m: np.ndarray, power: int) -> None:
        """use_rnb_data's prints, then main.c's check_messages and result line."""
        self._out += self._result_text(m, power)

    def _result_text(self, m: np.ndarray, power: int) -> bytes:
        """What use_rnb_data and main.c print for matrix m at `power`, diagnostics first."""
        t = rnb2013.trace(m, power)
        half = float(np.float32(math.pi) / np.float32(2))   # M_PI/2 in the AVR's float
        out = []
        if np.isfinite(t.alpha) and not -half <= t.alpha <= half:
            out.append(f"ERROR: alpha out of range (alpha: {avr_f(t.alpha)}, sensor {t.best_s})\r\n")
        if np.isfinite(t.beta) and not -half <= t.beta <= half:
            out.append(f"ERROR: beta out of range (beta: {avr_f(t.beta)}, emitter {t.best_e})\r\n")
        if np.isfinite(t.ec) and not t.ec > 0:
            out.append(f"ERROR: EC is negative (or zero)! oh, my (EC = {avr_f(t.ec)})\r\n")
        if power not in (250, 255):
            out.append(f"ERROR: Unexpected power: {power}\r\n" * t.inverse_calls)
        d = self.world.droplet
        if d.stray_message and self.rng.random() < d.stray_message:
            out.append("foo\r\n")     # another robot's ir_test payload, echoed by check_messages
        lam = ",".join("{" + ",".join(map(str, row)) + "}" for row in m.T.tolist())
        out.append("{Range-> %s,Bearing-> %s,Heading-> %s,ID-> 0,\\[Lambda]->{%s}}\r\n"
                   % (avr_f(t.range_cm), avr_f(_deg2013(t.bearing)), avr_f(_deg2013(t.heading)),
                      lam))
        return "".join(out).encode("latin-1")


def _deg2013(rad: float) -> float:
    """main.c's ``x*180/M_PI`` in the AVR's 32-bit float (no wrapping: atan2's pi prints 180)."""
    return rnb2013.to_degrees(rad)

