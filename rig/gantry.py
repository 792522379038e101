"""A GRBL 1.1 client for the gantry: send-and-wait streaming, status, homing, alarms.

One command a line; each is answered ``ok`` or ``error:N`` (streaming waits for
that answer before the next line). ``ok`` means accepted, not finished: a move
is complete when the status report says ``Idle`` at the commanded machine
position. Moves are absolute in machine coordinates, ``G53 G0 X.. Y.. Z..``
(G53 ignores every work offset, so nothing depends on G54 being zero).

Status reports look like ``<Idle|MPos:-10.000,-360.000,-180.000|FS:0,0|Enc:-10.012>``;
fields may come in any order and unknown fields are kept. ``Enc`` is this rig's
extension: the linear actuator's encoder in mm.

What stock GRBL 1.1h does that the client allows for: a line holds at most 79
characters after spaces are dropped (``LINE_MAX``) and the RX buffer 128 bytes
(``[OPT:...,15,128]``): longer lines are refused here, before sending. After
ALARM:1 or ALARM:2 the controller answers nothing, not even ``?``, until a soft
reset: the client remembers the lock and raises GrblAlarm at once instead of
waiting. Homing leaves the machine at minus the pull-off ($27) unless the build
sets the origin (``Z`` in ``[OPT:]``): `home_position`. Opening the port resets
the controller (banner); `wait_banner` / `soft_reset` take it.
"""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from dataclasses import dataclass, field

from analysis.errors import InputError
from rig.kinematics import home_position
from rig.link import Link, LinkTimeout, edit_distance

BANNER_RE = re.compile(r"^Grbl (\S+) \['\$' for help\]$")
OPT_RE = re.compile(r"^\[OPT:([A-Za-z0-9+*$#]*),(\d+),(\d+)\]$")
LINE_MAX = 79          # characters of a line after spaces are dropped (LINE_BUFFER_SIZE - 1)
CRITICAL_ALARMS = (1, 2)   # hard and soft limit: nothing is answered until a reset
STATUS_TRIES = 6      # '?' asked again after a garbled or lost report, before it is a fault
HOME_POLL_S = 2.0     # wall seconds between status polls while waiting for the ok of $H
ALARM_DRAIN_S = 0.5   # wall seconds to wait for a line's own response after its ALARM:N
FIRST_POLL_S = 0.0005   # wall seconds before the second status poll of a move (then doubling)
AGREE_TRIES = 12      # status reports read for two that agree (state, MPos, Enc)
BANNER_EDITS = 4      # a banner damaged by this many bytes still proves the reset

#: GRBL 1.1 error codes (the ones a rig meets; others print as "error:N").
ERROR_CODES = {
    1: "G-code words consist of a letter and a value. Letter was not found",
    2: "Numeric value format is not valid or missing an expected value",
    3: "Grbl '$' system command was not recognized or supported",
    4: "Negative value received for an expected positive value",
    5: "Homing cycle is not enabled via settings",
    6: "Minimum step pulse time must be greater than 3usec",
    7: "EEPROM read failed. Reset and restored to default values",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE",
    9: "G-code locked out during alarm or jog state",
    10: "Soft limits cannot be enabled without homing also enabled",
    11: "Max characters per line exceeded. Line was not processed and executed",
    12: "Grbl '$' setting value exceeds the maximum step rate supported",
    13: "Safety door detected as opened and door state initiated",
    14: "Build info or startup line exceeded EEPROM line length limit",
    15: "Jog target exceeds machine travel. Command ignored",
    16: "Jog command with no '=' or contains prohibited g-code",
    17: "Laser mode requires PWM output",
    20: "Unsupported or invalid g-code command found in block",
    21: "More than one g-code command from same modal group found in block",
    22: "Feed rate has not yet been set or is undefined",
    23: "G-code command in block requires an integer value",
    24: "Two G-code commands that both require the use of the XYZ axis words were detected in the block",
    25: "A G-code word was repeated in the block",
    26: "A G-code command implicitly or explicitly requires XYZ axis words in the block, but none were detected",
    27: "N line number value is not within the valid range of 1 - 9,999,999",
    28: "A G-code command was sent, but is missing some required P or L value words in the line",
    29: "Grbl supports six work coordinate systems G54-G59. G59.1, G59.2, and G59.3 are not supported",
    30: "The G53 G-code command requires either a G0 seek or G1 feed motion mode to be active",
    31: "There are unused axis words in the block and G80 motion mode cancel is active",
    32: "A G2 or G3 arc was commanded but there are no XYZ axis words in the selected plane to trace the arc",
    33: "The motion command has an invalid target",
    34: "A G2 or G3 arc, traced with the radius definition, had a mathematical error",
    35: "A G2 or G3 arc, traced with the offset definition, is missing the IJK offset word",
    36: "There are unused, leftover G-code words that aren't used by any command in the block",
    37: "The G43.1 dynamic tool length offset command cannot apply an offset to an axis other than its configured axis",
    38: "Tool number greater than max supported value",
}

#: GRBL 1.1 alarm codes.
ALARM_CODES = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate halt",
    2: "G-code motion target exceeds machine travel. Machine position safely retained",
    3: "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely",
    4: "Probe fail. The probe is not in the expected initial state",
    5: "Probe fail. Probe did not contact the workpiece",
    6: "Homing fail. Reset during active homing cycle",
    7: "Homing fail. Safety door was opened during active homing cycle",
    8: "Homing fail. Cycle failed to clear limit switch when pulling off",
    9: "Homing fail. Could not find limit switch within search distance",
}


class GrblError(RuntimeError):
    """GRBL answered ``error:N`` (``code`` is N)."""

    def __init__(self, code: int, command: str):
        self.code = code
        self.command = command
        super().__init__(f"GRBL error:{code} ({ERROR_CODES.get(code, 'unknown error')}) for {command!r}")


class GrblAlarm(RuntimeError):
    """GRBL is in alarm (``ALARM:N`` or state Alarm); motion is locked until $H or $X."""

    def __init__(self, code: int | None, context: str = ""):
        self.code = code
        what = f"ALARM:{code} ({ALARM_CODES.get(code, 'unknown alarm')})" if code else "Alarm state"
        super().__init__(f"GRBL {what}" + (f" during {context}" if context else ""))


class SoftLimitAlarm(GrblAlarm):
    """``ALARM:2``: a target beyond the travel (soft limits), refused before any motion, so
    the machine position is kept (GRBL's own text): a reset and ``$X`` recover it, no homing."""


class GrblProtocolError(RuntimeError):
    """A reply that is not GRBL (a garbled status report or an unexpected line)."""


class GrblUnsupported(GrblProtocolError, InputError):
    """A controller this host cannot work with as it is (homing leaves the machine
    where its own $27 and [OPT:] say it should not); the CLI prints it on one line."""


@dataclass(frozen=True)
class Status:
    """One status report: state (``Idle``, ``Run``, ``Hold``, ``Alarm``, ...), positions in mm/deg."""

    state: str
    substate: str | None
    mpos: tuple[float, ...]
    enc_x_mm: float | None
    fields: dict[str, str] = field(default_factory=dict)

    @property
    def idle(self) -> bool:
        return self.state == "Idle"


def _floats(text: str, key: str, raw: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise GrblProtocolError(f"bad {key} in status report {raw!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise GrblProtocolError(f"non-finite {key} in status report {raw!r}")
    return vals


def parse_status(line: str, wco: tuple[float, ...] | None = None) -> Status:
    """Parse ``<State[:sub]|MPos:x,y,z|...|Enc:x>``; WPos is turned into MPos with `wco`."""
    if not (line.startswith("<") and line.endswith(">")) or len(line) < 3:
        raise GrblProtocolError(f"not a status report: {line!r}")
    parts = line[1:-1].split("|")
    state, _, sub = parts[0].partition(":")
    if not state or not state.isalpha():
        raise GrblProtocolError(f"bad state in status report {line!r}")
    fields: dict[str, str] = {}
    for p in parts[1:]:
        key, sep, val = p.partition(":")
        if not sep or not key:
            raise GrblProtocolError(f"bad field {p!r} in status report {line!r}")
        fields[key] = val
    if "WCO" in fields:
        wco = _floats(fields["WCO"], "WCO", line)
    if "MPos" in fields:
        mpos = _floats(fields["MPos"], "MPos", line)
    elif "WPos" in fields and wco is not None:
        wpos = _floats(fields["WPos"], "WPos", line)
        if len(wpos) != len(wco):
            raise GrblProtocolError(f"WPos and WCO differ in length in {line!r}")
        mpos = tuple(w + o for w, o in zip(wpos, wco))
    else:
        raise GrblProtocolError(f"no machine position in status report {line!r}")
    if len(mpos) < 3:
        raise GrblProtocolError(f"status report has {len(mpos)} axes, need 3: {line!r}")
    enc = None
    if "Enc" in fields:
        (enc,) = _floats(fields["Enc"], "Enc", line)[:1]
    return Status(state=state, substate=sub or None, mpos=mpos, enc_x_mm=enc, fields=fields)


class GrblClient:
    """Talks GRBL over a Link. Every wait has a timeout (wall seconds)."""

    def __init__(self, link: Link, line_timeout: float = 2.0, reset_timeout: float = 5.0,
                 poll_s: float = 0.02):
        self.link = link
        self.line_timeout = line_timeout
        self.reports_asked_again = 0     # status reports garbled or lost, then asked again
        self.holds_resumed = 0           # feed holds the line made (a byte flipped into '!')
        self.reset_timeout = reset_timeout
        self.poll_s = poll_s
        self.messages: list[str] = []   # [MSG:...] and other informational lines seen
        self.banner: str | None = None
        self._wco: tuple[float, ...] | None = None
        self.options = ""               # the [OPT:] letters of the build ($I)
        self.rx_buffer_size = 128       # bytes, from [OPT:] (stock: 128)
        self.last_settings: dict[int, float] | None = None
        self.locked: int | None = None  # ALARM:1/2 seen: silent until a soft reset

    @property
    def origin_at_home(self) -> bool:
        """The build sets machine zero at the homed position (HOMING_FORCE_SET_ORIGIN)."""
        return "Z" in self.options

    def _alarm(self, reply: str, context: str) -> GrblAlarm:
        code = _code(reply)
        if code in CRITICAL_ALARMS:
            self.locked = code
        return (SoftLimitAlarm if code == 2 else GrblAlarm)(code, context)

    def _check_unlocked(self, context: str) -> None:
        if self.locked is not None:
            raise GrblAlarm(self.locked, f"{context} (locked: nothing is answered until a reset)")

    # -- lines -----------------------------------------------------------------
    def _readline(self, timeout: float) -> str:
        return self.link.readline(timeout).decode("ascii", errors="replace").strip()

    def command(self, line: str, timeout: float | None = None) -> list[str]:
        """Send one line and wait for ``ok``; return the lines before it.

        Raises GrblError for ``error:N``, GrblAlarm for ``ALARM:N`` (at once while the
        controller is locked by ALARM:1/2), GrblProtocolError for a line GRBL would not
        take (over 79 characters without spaces, or over its RX buffer), LinkTimeout.
        """
        self._check_unlocked(repr(line))
        packed = "".join(line.split())
        if len(packed) > LINE_MAX or len(line) + 1 > self.rx_buffer_size:
            raise GrblProtocolError(f"{self.link.name}: line too long for GRBL ({len(packed)} "
                                    f"characters without spaces, {LINE_MAX} max; "
                                    f"{self.rx_buffer_size}-byte RX buffer): {line!r}")
        self.link.write(line.encode("ascii") + b"\n")
        return self._wait_ok(line, self.line_timeout if timeout is None else timeout)

    def _drain_response(self, line: str) -> None:
        """After ``ALARM:N`` for `line`: take the line's own response, which still comes
        (``ok`` after ALARM:2, ``error:9`` after ALARM:1: one response per line), so the
        next command does not read it as its reply. Stock GRBL may send none until a
        reset: give up after ALARM_DRAIN_S."""
        deadline = time.monotonic() + ALARM_DRAIN_S
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                reply = self._readline(left)
            except LinkTimeout:
                return
            if reply == "ok" or reply.startswith("error:"):
                return
            if BANNER_RE.match(reply):
                self.banner = reply
                return
            if reply.startswith("[MSG:"):
                self.messages.append(reply)

    def _replies(self, timeout: float, what: str):
        """The lines that arrive within ``timeout`` wall seconds, one at a time; LinkTimeout
        ("no <what> within ...") when the time is up before the caller has what it waits for."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkTimeout(f"{self.link.name}: no {what} within {timeout:g} s")
            yield self._readline(left)

    def _wait_ok(self, line: str, timeout: float) -> list[str]:
        lines: list[str] = []
        for reply in self._replies(timeout, f"'ok' for {line!r}"):
            if reply == "ok":
                return lines
            if reply.startswith("error:"):
                raise GrblError(_code(reply), line)
            if reply.startswith("ALARM:"):
                exc = self._alarm(reply, line)
                if self.locked is None:
                    self._drain_response(line)
                raise exc
            if BANNER_RE.match(reply):
                self.banner = reply
                raise GrblAlarm(None, f"{line!r} (the controller reset)")
            if reply.startswith("<"):
                continue  # a late status report
            if reply.startswith("[MSG:"):
                self.messages.append(reply)
                continue
            lines.append(reply)

    # -- real-time commands ----------------------------------------------------
    def status(self, timeout: float | None = None) -> Status:
        """Send ``?`` and parse the report (ALARM lines seen meanwhile raise GrblAlarm;
        so does a locked controller, which would not answer). ``?`` changes nothing, so a
        garbled or lost report is asked again, ``STATUS_TRIES`` times in all, before it is a
        fault (on a noisy line most reports of 70 bytes are damaged)."""
        last: Exception | None = None
        for k in range(STATUS_TRIES):
            try:
                return self._status_once(timeout)
            except (GrblProtocolError, LinkTimeout) as exc:
                last = exc
                if k < STATUS_TRIES - 1:
                    self.reports_asked_again += 1
        assert last is not None
        raise last

    def status_agreed(self, timeout: float | None = None, tries: int = AGREE_TRIES,
                      first: Status | None = None) -> Status:
        """A status report confirmed by a second one with the same state, MPos and encoder.
        A report has no checksum: a digit flipped or lost on the line gives a well-formed
        report of another position, so a position the host acts on (homed or not, at the
        target or not, steps missed or not) is read until two reports agree. Only for a
        machine at rest (a moving one's reports differ). `first`: a report already read."""
        seen: Counter = Counter()
        if first is not None:
            seen[_status_key(first)] += 1
        last: Exception | None = None
        for _ in range(tries):
            try:
                st = self.status(timeout)   # LinkTimeout (no answer at all) propagates
            except GrblProtocolError as exc:
                last = exc
                continue
            key = _status_key(st)
            seen[key] += 1
            if seen[key] >= 2:
                return st
            self.reports_asked_again += 1
        if last is not None and not seen:
            raise last
        raise GrblProtocolError(f"{self.link.name}: {tries} status reports, no two agreeing "
                                f"(line noise: {len(seen)} different positions)")

    def _status_once(self, timeout: float | None) -> Status:
        self._check_unlocked("status")
        timeout = self.line_timeout if timeout is None else timeout
        self.link.write(b"?")
        for reply in self._replies(timeout, "status report"):
            if reply.startswith("<"):
                st = parse_status(reply, self._wco)
                if "WCO" in st.fields:
                    self._wco = _floats(st.fields["WCO"], "WCO", reply)
                return st
            if reply.startswith("ALARM:"):
                raise self._alarm(reply, "status")
            if BANNER_RE.match(reply):
                self.banner = reply
            elif reply.startswith("[MSG:"):
                self.messages.append(reply)

    def feed_hold(self) -> None:
        """``!``: decelerate to a stop (state Hold), keeping position."""
        self.link.write(b"!")

    def resume(self) -> None:
        """``~``: resume after a feed hold."""
        self.link.write(b"~")

    def soft_reset(self) -> str:
        """0x18: reset GRBL and wait for the banner; return it."""
        self.link.write(b"\x18")
        return self.wait_banner()

    def wait_banner(self, timeout: float | None = None) -> str:
        """Wait for ``Grbl 1.1h ['$' for help]`` (after a reset or a reconnect). A banner with
        a few bytes garbled or lost (``BANNER_EDITS``) proves the reset as well as an intact
        one; the one last seen intact is kept."""
        timeout = self.reset_timeout if timeout is None else timeout
        for reply in self._replies(timeout, "GRBL banner"):
            if BANNER_RE.match(reply) or self._banner_like(reply):
                if BANNER_RE.match(reply) or self.banner is None:
                    self.banner = reply
                self._wco = None
                self.locked = None
                return self.banner
            if reply.startswith("[MSG:"):
                self.messages.append(reply)

    def _banner_like(self, reply: str) -> bool:
        want = self.banner or "Grbl 1.1h ['$' for help]"
        return (abs(len(reply) - len(want)) <= BANNER_EDITS
                and edit_distance(reply, want, BANNER_EDITS) <= BANNER_EDITS)

    # -- system commands -------------------------------------------------------
    def home_position(self) -> tuple[float, float, float] | None:
        """Where homing leaves the machine (from ``$$`` and ``[OPT:]``; None before ``$$``)."""
        s = self.last_settings
        if s is None or any(n not in s for n in (27, 100, 101, 102)):
            return None
        return home_position(s, origin_at_home=self.origin_at_home).as_tuple()

    def _home_cycle(self, timeout: float) -> None:
        """Send ``$H`` and wait for its ``ok``; every ``HOME_POLL_S`` without it, ask ``?``: an
        Idle report means the cycle ended and its ``ok`` was lost on the line (a noisy line
        would otherwise cost the whole homing timeout). A late ``ok`` is skipped by the
        status read (the line never reorders: it comes before the report)."""
        if timeout <= HOME_POLL_S:
            self.command("$H", timeout=timeout)
            return
        deadline = time.monotonic() + timeout
        self._check_unlocked("'$H'")
        self.link.write(b"$H\n")
        while True:
            left = deadline - time.monotonic()
            try:
                self._wait_ok("$H", max(0.0, min(left, HOME_POLL_S)))
                return
            except LinkTimeout:
                if time.monotonic() >= deadline:
                    raise
            try:
                st = self.status_agreed()
            except (LinkTimeout, GrblProtocolError):
                if time.monotonic() >= deadline:
                    raise
                continue
            if st.state == "Idle":
                expect = self.home_position()
                if expect is not None and any(
                        abs(a - b) > 0.5 / self.last_settings[100 + i] + 1e-3
                        for i, (a, b) in enumerate(zip(st.mpos, expect))):
                    # Idle away from home: the $H never arrived (a garbled line), not a lost ok
                    raise GrblProtocolError(f"{self.link.name}: no 'ok' for '$H' and the "
                                            "machine is Idle away from home")
                return

    def home(self, timeout: float = 180.0) -> Status | None:
        """``$H``: run the homing cycle (GRBL answers ``ok`` when it is done). Once ``$$``
        has been read, the position after it is checked (minus the pull-off, or 0 on a
        build that sets the origin) and the status returned; GrblProtocolError if it is
        elsewhere (the host would place every pose wrong)."""
        self._home_cycle(timeout)
        expect = self.home_position()
        if expect is None:
            return None
        st = self.status_agreed()
        tol = [0.5 / self.last_settings[100 + i] + 1e-3 for i in range(3)]
        if any(abs(a - b) > t for a, b, t in zip(st.mpos, expect, tol)):
            where = ",".join(f"{v:.3f}" for v in st.mpos[:3])
            want = ",".join(f"{v:.3f}" for v in expect)
            raise GrblUnsupported(f"{self.link.name}: after $H the machine is at {where}, "
                                    f"expected {want} (pull-off $27 = {self.last_settings[27]:g}"
                                    f"{', origin at home' if self.origin_at_home else ''})")
        return st

    def unlock(self) -> None:
        """``$X``: clear an alarm lock without homing."""
        self.command("$X")

    def settings(self) -> dict[int, float]:
        """``$$``: the settings as {n: value}."""
        out: dict[int, float] = {}
        for line in self.command("$$"):
            m = re.match(r"^\$(\d+)=(-?[0-9.]+)", line)
            if m:
                out[int(m.group(1))] = float(m.group(2))
        if not out:
            raise GrblProtocolError(f"{self.link.name}: '$$' returned no settings")
        self.last_settings = out
        return out

    def build_info(self) -> str:
        """``$I``: the build info lines joined (``[VER:1.1h.20190830:] [OPT:V,15,128]``);
        the ``[OPT:]`` letters and RX buffer size are kept (`options`, `rx_buffer_size`)."""
        lines = self.command("$I")
        for text in lines:
            m = OPT_RE.match(text)
            # an RX buffer that cannot hold one whole line is no GRBL build: the reply lost a
            # digit on the wire ('128' read as '28'), and the line is not believed at all
            if m and int(m.group(3)) > LINE_MAX:
                self.options = m.group(1)
                self.rx_buffer_size = int(m.group(3))
        return " ".join(lines)

    # -- motion ----------------------------------------------------------------
    def move_to(self, x_mm: float, y_deg: float, z_deg: float) -> None:
        """Queue an absolute rapid move in machine coordinates (returns on ``ok``)."""
        self.command(f"G53 G0 X{x_mm:.3f} Y{y_deg:.3f} Z{z_deg:.3f}")

    def wait_idle(self, target: tuple[float, float, float] | None = None,
                  timeout: float = 60.0, tol: tuple[float, ...] = (1e-3, 1e-3, 1e-3),
                  start: tuple[float, ...] | None = None) -> Status:
        """Poll ``?`` until Idle (and within `tol` of `target` when given); GrblAlarm on Alarm.

        `tol` should be about half a step: GRBL reports steps / its own steps-per-unit.
        The pause between polls starts at FIRST_POLL_S and doubles up to ``poll_s``: a move
        that is already over (a short one, or the emulator in virtual time) costs one or two
        polls instead of a full ``poll_s``, a long one is polled at ``poll_s``. A completed
        feed hold (``Hold:0``: the host never sends ``!``) is resumed with ``~``. An Idle at the
        target is confirmed by a second report (``status_agreed``). With `start` (where the
        move began), two agreeing reports Idle away from both raise ``WentElsewhere``: the
        line was garbled into another valid target, and the machine is where it says."""
        deadline = time.monotonic() + timeout
        pause = min(FIRST_POLL_S, self.poll_s)
        while True:
            st = self.status()
            if st.state == "Alarm":
                raise GrblAlarm(self.locked, "move")
            if st.state == "Hold" and st.substate == "0":
                # a feed hold the host never asked for: a byte of a line flipped into '!'
                # (a space or a '1' is one bit from it), which GRBL acts on at once; '~'
                # resumes the planned motion
                self.holds_resumed += 1
                self.resume()
            if st.idle and (target is None or near_position(st.mpos, target, tol)):
                st = self.status_agreed(first=st)
                if st.state == "Alarm":
                    raise GrblAlarm(self.locked, "move")
                if st.idle and (target is None or near_position(st.mpos, target, tol)):
                    return st
            elif (st.idle and start is not None and target is not None
                  and not near_position(st.mpos, start, tol)):
                st = self.status_agreed(first=st)
                if (st.idle and not near_position(st.mpos, start, tol)
                        and not near_position(st.mpos, target, tol)):
                    raise WentElsewhere(f"{self.link.name}: Idle at {st.mpos[:3]}, not at the "
                                        f"target {target} (a garbled move line)", st)
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"{self.link.name}: not Idle at {target} within {timeout:g} s "
                                  f"(last: {st.state} {st.mpos})")
            time.sleep(pause)
            pause = min(2.0 * pause, self.poll_s)


class WentElsewhere(GrblProtocolError):
    """A move ended Idle at a position that is neither its start nor its target (``status``:
    the agreed report): its line was garbled into another valid target."""

    def __init__(self, message: str, status: Status):
        self.status = status
        super().__init__(message)


def near_position(pos: tuple[float, ...], target: tuple[float, ...],
                  tol: tuple[float, ...]) -> bool:
    return all(abs(a - b) <= t for a, b, t in zip(pos, target, tol))


def _status_key(st: Status) -> tuple:
    return (st.state, st.substate, tuple(st.mpos[:3]), st.enc_x_mm)


def _code(reply: str) -> int | None:
    try:
        return int(reply.split(":", 1)[1])
    except (IndexError, ValueError):
        return None
