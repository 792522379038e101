"""The Droplet console client (the paper's 264557f firmware, and later builds).

Works with the 264557f console as it is (docs/protocol.md): no ``get_id``
(an unknown command means "ID unknown"); commands paced so none arrives within
5 RTC ticks of the previous one (the firmware silently ignores it), unless the
last reply proves the device's time has moved on (a measurement outcome comes
>= 100 ticks after its command) or the device is the emulator's extended build
(it answers ``sim_clock`` and has no such rule); the firmware's diagnostic
prints (``ERROR: alpha out of range ...``, ``ERROR: Unexpected power: N``,
``#ERRn#`` glued to the front of the next line, ``IR busy ...``, echoed IR
messages) are skipped, counted in ``DropletClient.diagnostics`` and logged
(logger ``rig.droplet``); the echo of every command is checked: a measurement
whose echo did not come back intact may have run at another power (the
firmware ``atoi``s the argument) and is discarded (EchoMismatch, a ParseError:
the engine retries it).

The console echoes what it is sent; the client consumes the echo. The result line is parsed
strictly (``rig.result_line``).

Checksum mode (``rnb_ck 1``, an extension): every result and error line ends
`` *XXXXXXXX``, the CRC-32 (zlib) of the bytes before `` *`` in upper-case hex.
A device that does not know the command (real 2013 firmware) answers
``\\tCommand ( rnb_ck 1 ) not recognized.`` and the client works without it.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections import Counter
from typing import Iterator

from droplet_firmware import range_algorithms
from rig.link import Link, LinkTimeout, edit_distance
from rig.line_repair import repair_result_line
from rig.result_line import (CHECKSUM_RE, ParseError, RnbResult, parse_result_line,
                             printed_angles_agree, printed_range_agrees, range_proves_power,
                             strip_checksum)

log = logging.getLogger("rig.droplet")

GAVE_UP = "ERROR: Gave up hearing from other droplet."
NOT_OK = "ERROR: RNB request failed. Not ok to send."   # printed without a line end

# 264557f timing (Range_Algorithms.h, droplet_init.c: every firmware "ms" is an RTC tick of
# 1/1024 s): a measurement ends 5 + 100 ticks + 12 ms baseline + 5 tries of (0.125 s IR
# packet + 0.511 s readings) + 4 x 1000 ticks after its command: 7.2 s to "Gave up".
RTC_TICK_S = 1 / 1024
COMMAND_GAP_TICKS = 5
GIVE_UP_S = (105 * RTC_TICK_S + 0.012 + 5 * (0.125 + 0.511) + 4 * 1000 * RTC_TICK_S)
MEASURE_TIMEOUT_S = math.ceil(GIVE_UP_S + 2.5)   # margin: 21 x 10 ms busy polls a try, printing
# The host's gap between commands: 5 ticks, plus the OS and USB adapter's scheduling jitter.
COMMAND_GAP_S = COMMAND_GAP_TICKS * RTC_TICK_S + 0.015

# bytes the firmware prints without a line end (glued to the front of whatever follows)
GLUED = (b"#ERR1#", b"#ERR2#", b"#ERR3#", NOT_OK.encode("ascii"))
_DIAGNOSTIC_RES = (
    ("alpha out of range", re.compile(r"ERROR: alpha out of range \(alpha: \S+, sensor \d+\)")),
    ("beta out of range", re.compile(r"ERROR: beta out of range \(beta: \S+, emitter \d+\)")),
    ("EC not positive", re.compile(r"ERROR: EC is negative \(or zero\)! oh, my \(EC = \S+\)")),
    ("unexpected power", re.compile(r"ERROR: Unexpected power: \d+")),
    ("IR error", re.compile(r"#ERR[123]#")),
    ("IR busy", re.compile(r"IR busy: -?\d+ (?:TX|RX)|IR busy fixed itself \(probably OK\)"
                           r"|IR fixed busy !!! \(probably bad\)")),
    ("unread IR message", re.compile(r"- unread message available -")),
)
_IR_BUSY_TX = re.compile(r"IR busy: -?\d+ TX")

VERIFY_LEARN = 10             # this many disagreeing lines and none agreeing: another estimator
ECHO_STALL_S = 0.1            # an echo without its line end for this long: the end was lost
ECHO_WAIT_S = 0.25            # no echo at all for this long: end the line anyway (see send)
NEAR_EDITS = 6                # a firmware outcome line garbled by this many bytes is still known
_NOT_RECOGNIZED = re.compile(r"\(.*\)")

_UNKNOWN_RE = re.compile(r"^\s*Command \( (.*) \) not recognized\.\s*$")


class RnbFailed(RuntimeError):
    """The firmware printed an error line instead of a result (``line`` is that line)."""

    def __init__(self, line: str):
        self.line = line
        super().__init__(line)


class CommandRefused(RuntimeError):
    """The firmware refused the command (``ERROR: bad argument ...``, ``ERROR: no amplitude table ...``):
    retrying will not help."""


class UnknownCommand(RuntimeError):
    """The console answered ``Command ( ... ) not recognized.``."""


class BatchEnded(ParseError):
    """``RNB done`` arrived before the batch's count of outcomes."""


class LineConsumed(ParseError):
    """A failed attempt whose output has been read to its end (nothing to resync)."""


class EchoMismatch(LineConsumed):
    """The echo of a command did not come back intact: what the device ran is unverified."""


def _noisy(exc: ParseError) -> ParseError:
    """``exc`` for a line of a result line's exact shape (it parsed): line noise."""
    exc.noise = True
    return exc


class CorruptLine(LineConsumed):
    """A result line that is not what the firmware printed (bad syntax, or its printed
    bearing/heading disagree with its matrix). ``cause``: ``syntax``, ``checksum`` or
    ``estimate`` (the engine counts them apart)."""

    cause = "syntax"


def _corrupt(message: str, cause: str) -> CorruptLine:
    exc = CorruptLine(message)
    exc.cause = cause
    return exc


def diagnostic_kind(text: str) -> str | None:
    """The kind of a known firmware diagnostic line (``"unexpected power"``, ...), else None."""
    for kind, pat in _DIAGNOSTIC_RES:
        if pat.fullmatch(text):
            return kind
    return None


def _expect(reply: str, pattern: str, command: str) -> re.Match:
    """`reply` fully matched by `pattern`; a ParseError naming `command` when it is not."""
    m = re.fullmatch(pattern, reply)
    if m is None:
        raise ParseError(f"unexpected reply to {command}: {reply!r}")
    return m


class DropletClient:
    """Talks to the RX Droplet's console over a Link (wall-second timeouts)."""

    def __init__(self, link: Link, n: int = 6, line_timeout: float = 1.0,
                 measure_timeout: float = MEASURE_TIMEOUT_S):
        self.link = link
        self.n = n
        self.line_timeout = line_timeout
        self.measure_timeout = measure_timeout
        self.checksum = False
        self.paced = True                  # keep COMMAND_GAP_S between commands
        self.diagnostics: Counter[str] = Counter()   # skipped lines by kind
        self._has_clock: bool | None = None
        self._has_batch: bool | None = None
        self._pending: list[bytes] = []
        self._last_write = -math.inf
        self._time_proven = True           # the last reply shows the device's clock moved on
        self.last_echo = "ok"              # the last command's echo: "ok", "missing", "garbled"
        # without checksums, result lines are checked against their own printed estimate
        # (None: learning; off after VERIFY_LEARN disagreements and no agreement)
        self.verify_estimate: bool | None = None if n == range_algorithms.N else False
        self._verify_fails = 0
        # ... and their printed range against the matrix at the power asked (learned the same way)
        self.verify_range: bool | None = None if n == range_algorithms.N else False
        self._range_fails = 0
        self._power: int | None = None     # the power byte of the measurement being read
        self.repaired_lines = 0            # damaged result lines repaired (line_repair) and kept
        self.terminators_sent = 0          # bare line ends sent for a command whose end was lost
        self.echoes_damaged = 0            # command echoes garbled or missing (counted, not logged)

    # -- lines -----------------------------------------------------------------
    def _readline(self, timeout: float) -> bytes:
        if self._pending:
            return self._pending.pop(0)
        return self.link.readline(timeout, glued=GLUED)

    def _skip(self, line: bytes) -> bool:
        """True (logged and counted) for a firmware diagnostic line."""
        text = line.decode("ascii", errors="replace").strip()
        kind = "boot" if text == "Initialized." else diagnostic_kind(text)
        if kind is None:
            return False
        self.diagnostics[kind] += 1
        log.info("%s: skipped firmware line %r", self.link.name, text[:80])
        return True

    def _pace(self) -> None:
        """Wait until COMMAND_GAP_S has passed since the last command, unless not needed."""
        if not self.paced or self._time_proven:
            return
        wait = COMMAND_GAP_S - (time.monotonic() - self._last_write)
        if wait > 0:
            time.sleep(wait)

    def send(self, text: str) -> bool:
        """Write one command line (paced) and consume its echo; True if the echo came back intact.

        Diagnostic lines before the echo are skipped; a line that is not the echo is kept
        as the reply (the echo was lost).
        """
        self._pace()
        self.link.write(text.encode("ascii") + b"\n")
        self._last_write = time.monotonic()
        self._time_proven = False
        want = text.encode("ascii")
        deadline = time.monotonic() + self.line_timeout
        ended = False
        while True:
            left = max(deadline - time.monotonic(), 0.0)
            try:
                line = self.link.readline(left if ended else min(left, ECHO_STALL_S),
                                          glued=GLUED)
            except LinkTimeout:
                quiet = time.monotonic() - self._last_write >= ECHO_WAIT_S
                if not ended and (self._echo_unterminated(text) or quiet):
                    # the echo came without its line end, or not at all: the command's own
                    # line end may have been lost on the way in, and the console holds the
                    # line (a console, or a link, that passes output on by lines shows
                    # nothing of it). A bare line end ends it; when the echo itself was what
                    # got lost, it is an empty line, which does nothing on either console.
                    ended = True
                    self.terminators_sent += 1
                    self.link.write(b"\n")
                    self._last_write = time.monotonic()
                    deadline = time.monotonic() + self.line_timeout
                    continue
                if time.monotonic() < deadline:
                    continue
                self._echo_fault(text, None)
                return False
            if line.strip() == want:
                self.last_echo = "ok"
                return True
            if self._skip(line):
                continue
            if _is_echo(line, text):
                self._echo_fault(text, line)
                return False
            self._pending.append(line)
            self._echo_fault(text, None)
            return False

    def _echo_unterminated(self, text: str) -> bool:
        part = self.link.partial()
        return bool(part) and (text.encode("ascii").startswith(part) or _is_echo(part, text))

    def _echo_fault(self, text: str, got: bytes | None) -> None:
        """Count a damaged echo; the first of each kind (garbled, missing) of this client is a
        warning, the rest are counted only (``echoes_damaged``, in stop.json and ``runs``'
        counts): on a noisy line there is one a few commands."""
        self.last_echo = "missing" if got is None else "garbled"
        kind = "echo mismatch" if got is not None else "echo missing"
        self.diagnostics[kind] += 1
        self.echoes_damaged += 1
        first = self.diagnostics[kind] == 1
        log.log(logging.WARNING if first else logging.DEBUG, "%s: echo of %r %s%s",
                self.link.name, text, "missing" if got is None else f"came back as {got[:40]!r}",
                " (further damaged echoes are counted, not logged: echoes_damaged)"
                if first else "")

    def _reply(self, command: str, timeout: float | None = None) -> str:
        """One reply line to `command` (UnknownCommand when the console does not know it)."""
        deadline = time.monotonic() + (self.line_timeout if timeout is None else timeout)
        while True:
            line = self._readline(max(deadline - time.monotonic(), 0.0))
            if not self._skip(line):
                break
        _check_known(line, command, self.link.name)
        return line.decode("ascii", errors="replace").strip()

    def query(self, command: str, timeout: float | None = None) -> str:
        """Send `command` and return its one reply line (ParseError if the echo was garbled)."""
        self.send(command)
        garbled = self.last_echo == "garbled"
        reply = self._reply(command, timeout)
        if garbled:
            raise EchoMismatch(f"{self.link.name}: echo of {command!r} came back garbled")
        return reply

    def resync_quick(self) -> None:
        """Discard a boot message or stale output (quiet for 0.1 s, at most 1 s)."""
        self._pending.clear()
        self.link.drain(quiet_s=0.1, max_s=1.0)

    def resync(self) -> None:
        """Discard whatever is still arriving (after a timeout or a lost reply)."""
        self._pending.clear()
        self.link.drain(quiet_s=0.3, max_s=self.measure_timeout)
        self._time_proven = True   # quiet for 0.3 s: far more than 5 ticks since the last command

    # -- identity and settings -------------------------------------------------
    def get_id(self) -> int | None:
        """``get_id``: this Droplet's id (``My ID is: %04X``); None when the firmware lacks it
        (264557f) or answers in another format (later builds)."""
        try:
            reply = self.query("get_id")
        except UnknownCommand:
            return None
        m = re.fullmatch(r"My ID is: ([0-9A-Fa-f]{1,4})", reply)
        if m is None:
            if reply.startswith("ERROR") or _is_echo(reply.encode("ascii", "replace"), "get_id"):
                raise ParseError(f"unexpected reply to get_id: {reply!r}")
            log.info("%s: get_id answered %r: id unknown", self.link.name, reply[:80])
            return None
        return int(m.group(1), 16)

    def set_tx(self, tx_id: int) -> int:
        """``rnb_tx <id>``: the Droplet to ask for blasts."""
        m = _expect(self.query(f"rnb_tx {tx_id:04X}"), r"TX ID: ([0-9A-Fa-f]{1,4})", "rnb_tx")
        return int(m.group(1), 16)

    def set_power(self, power: int) -> int:
        """``rnb_pw <power>``: the default emitter power byte (0..255)."""
        m = _expect(self.query(f"rnb_pw {int(power)}"), r"TX power: (\d+)", "rnb_pw")
        return int(m.group(1))

    def enable_checksum(self, on: bool = True) -> bool:
        """``rnb_ck 1``: True when the device answered ``Checksum: on``; False if it lacks the command."""
        try:
            reply = self.query(f"rnb_ck {1 if on else 0}")
        except UnknownCommand:
            self.checksum = False
            return False
        if reply not in ("Checksum: on", "Checksum: off"):
            raise ParseError(f"unexpected reply to rnb_ck: {reply!r}")
        self.checksum = reply == "Checksum: on"
        return self.checksum

    def clock(self) -> float | None:
        """``sim_clock``: virtual seconds spent (emulator only); None on real hardware."""
        if self._has_clock is False:
            return None
        try:
            reply = self.query("sim_clock", timeout=min(self.line_timeout, 0.5))
        except UnknownCommand:
            self._has_clock = False
            return None
        m = _expect(reply, r"Clock: (-?\d+(?:\.\d+)?) s", "sim_clock")
        self._has_clock = True
        self.paced = False   # the emulator's extended build: no 5-tick rule (docs/protocol.md)
        return float(m.group(1))

    def ir_read(self) -> list[int]:
        """``ir_read``: one raw ADC sample per sensor."""
        m = _expect(self.query("ir_read"), r"IR:((?: -?\d+)+)", "ir_read")
        return [int(v) for v in m.group(1).split()]

    # -- range and bearing -----------------------------------------------------
    def _outcome(self, command: str) -> RnbResult:
        """Read up to the outcome of a measurement: RnbResult, or raise RnbFailed / ParseError /
        CommandRefused / UnknownCommand / LinkTimeout; diagnostics and stray lines are skipped."""
        deadline = time.monotonic() + self.measure_timeout
        while True:
            line = self._readline(max(deadline - time.monotonic(), 0.0))
            _check_known(line, command, self.link.name)
            if line.startswith(b"RNB done:"):
                raise BatchEnded(f"batch ended early: {line[:40]!r}")
            if line.startswith(b"{") or b"[Lambda]" in line:
                self._time_proven = True
                try:
                    res = parse_result_line(line, n=self.n, checksum=self.checksum)
                except ParseError as exc:
                    res = self._repaired(line)
                    if res is None:
                        bad = _corrupt(str(exc), "checksum" if "checksum" in str(exc)
                                       else "syntax")
                        bad.noise = exc.noise        # the line's shape, for the engine's rule
                        raise bad from None
                return self._verified(res)
            body = line
            if self.checksum and CHECKSUM_RE.search(line):
                body = strip_checksum(line)
            text = body.decode("ascii", errors="replace").strip()
            if text in (GAVE_UP, NOT_OK):
                self._time_proven = True
                raise RnbFailed(text)
            if _near(text, GAVE_UP):   # the outcome, garbled: the measurement is over
                self._time_proven = True
                self.diagnostics["garbled outcome"] += 1
                raise RnbFailed(GAVE_UP)
            if _near(_NOT_RECOGNIZED.sub("()", text, count=1), "Command () not recognized."):
                # a "not recognized" answer with bytes garbled: the command arrived garbled
                # (no outcome will come), or the answer did: either way one failed attempt
                raise ParseError(f"{self.link.name}: garbled 'not recognized' answer to "
                                 f"{command!r}: {text[:60]!r}")
            if text.startswith(("ERROR: bad argument", "ERROR: no amplitude table")):
                raise CommandRefused(f"{self.link.name}: {text}")
            if text == "Initialized.":
                self._time_proven = True
                raise ParseError(f"{self.link.name}: the Droplet restarted during {command!r}")
            if self._skip(line):
                if _IR_BUSY_TX.fullmatch(text):   # Not ok to send follows, without a line end
                    deadline = min(deadline, time.monotonic() + self.line_timeout)
                continue
            self.diagnostics["unrecognised line"] += 1
            log.info("%s: skipped unrecognised line %r while waiting for %r", self.link.name,
                     text[:80], command)

    def _repaired(self, line: bytes) -> RnbResult | None:
        """The damaged result line `line` repaired (``rig.line_repair``), when the line's check
        is one this device has proven: its checksum, or the printed estimate (bearing and
        heading, and the range once it has agreed) that the firmware computes from the matrix."""
        if not self.checksum and self.verify_estimate is not True:
            return None
        power = self._power if (self.checksum or self.verify_range is True) else None
        res = repair_result_line(line, n=self.n, checksum=self.checksum, power=power)
        if res is not None:
            self.repaired_lines += 1
            self.diagnostics["repaired line"] += 1
        return res

    def _range_checked(self, res: RnbResult) -> RnbResult:
        """`res`, unless its printed range disagrees with its matrix at the power asked."""
        if self.verify_range is False or self._power is None:
            return res
        if printed_range_agrees(res, self._power):
            self.verify_range = True
            return res
        if self.verify_range is None:   # not proven on this device yet: kept, as before a check
            self._range_fails += 1
            if self._range_fails >= VERIFY_LEARN:
                self.verify_range = False
                log.warning("%s: the printed range never matches the 2013 estimate of the "
                            "matrix: range check off", self.link.name)
            return res
        self.diagnostics["range mismatch"] += 1
        raise _noisy(_corrupt(f"{self.link.name}: printed range disagrees with the matrix "
                              f"(corrupted line): {res.range_cm:.6f}", "estimate"))

    def _verified(self, res: RnbResult) -> RnbResult:
        """`res`, unless (without checksums) its printed estimate disagrees with its matrix."""
        if self.checksum:
            return self._range_checked(res)
        if self.verify_estimate is False:
            return res
        if printed_angles_agree(res):
            self.verify_estimate = True
            return self._range_checked(res)
        self._verify_fails += 1
        if self.verify_estimate is None and self._verify_fails >= VERIFY_LEARN:
            self.verify_estimate = False
            log.warning("%s: the printed bearing/heading never match the 2013 estimate of the "
                        "matrix: not the firmware the host knows; line check off", self.link.name)
            return res
        self.diagnostics["estimate mismatch"] += 1
        raise _noisy(_corrupt(f"{self.link.name}: printed bearing/heading disagree with the "
                              f"matrix (corrupted line): {res.bearing_deg:.6f}, "
                              f"{res.heading_deg:.6f}", "estimate"))

    def measure(self, power: int | None = None) -> RnbResult:
        """``rnb_c [power]``: one matrix, or RnbFailed / ParseError (EchoMismatch when the echo did
        not come back intact: the result, if any, is discarded) / LinkTimeout."""
        cmd = "rnb_c" if power is None else f"rnb_c {int(power)}"
        self._power = None if power is None else int(power) & 0xFF
        echoed = self.send(cmd)
        try:
            res = self._outcome(cmd)
        except CommandRefused:
            if echoed:
                raise
            raise EchoMismatch(f"{self.link.name}: {cmd!r} refused after a garbled echo") from None
        if not echoed:
            if self._power_proven(res):
                return res
            raise EchoMismatch(f"{self.link.name}: echo of {cmd!r} {self.last_echo}: result of "
                               "unverified power discarded")
        return res

    def _power_proven(self, res: RnbResult) -> bool:
        """A result whose command's echo came back damaged (or not at all) is kept when its
        own printed range proves it ran at the power asked (``range_proves_power``), on a
        device whose printed ranges have proven to be the 2013 firmware's."""
        if self.verify_range is not True or self._power is None:
            return False
        if range_proves_power(res, self._power):
            self.diagnostics["echo damaged, power proven by the range"] += 1
            return True
        return False

    @property
    def has_batch(self) -> bool | None:
        """Whether ``rnb_n`` is known (None until tried)."""
        return self._has_batch

    def measure_batch(self, count: int, power: int | None = None
                      ) -> Iterator[RnbResult | Exception]:
        """``rnb_n <count> [power]``: yield `count` outcomes (RnbResult, RnbFailed or ParseError).

        The batch ends with ``RNB done: ok/count``, which is checked. UnknownCommand when
        the firmware lacks ``rnb_n`` (then use ``measure``); LinkTimeout mid-batch propagates.
        A batch whose echo did not come back intact yields EchoMismatch for every matrix.
        """
        cmd = f"rnb_n {int(count)}" + ("" if power is None else f" {int(power)}")
        self._power = None if power is None else int(power) & 0xFF
        echoed = self.send(cmd)
        bad = EchoMismatch(f"{self.link.name}: echo of {cmd!r} {self.last_echo}: batch discarded")
        ok = 0
        for k in range(count):
            try:
                res = self._outcome(cmd)
            except UnknownCommand:
                if k == 0:
                    self._has_batch = False
                raise
            except BatchEnded as exc:
                raise ParseError(f"batch ended after {k} of {count} lines: {exc}") from None
            except CommandRefused:
                if echoed:
                    raise
                for _ in range(k, count):
                    yield bad
                return
            except (RnbFailed, ParseError) as exc:
                self._has_batch = True
                yield exc if echoed else bad
                continue
            self._has_batch = True
            ok += 1
            yield res if echoed else bad
        done = self._readline(self.line_timeout).decode("ascii", errors="replace").strip()
        m = re.fullmatch(r"RNB done: (\d+)/(\d+)", done)
        if m is None:
            raise ParseError(f"expected 'RNB done: {ok}/{count}', got {done[:80]!r}")
        if int(m.group(2)) != count:
            raise ParseError(f"batch summary {done!r} does not match count {count}")


def _is_echo(line: bytes, text: str) -> bool:
    """The console's echo of `text`, allowing two bytes corrupted, dropped or added."""
    got = line.decode("ascii", errors="replace").strip()
    if got == text:
        return True
    if got.startswith(("{", "ERROR", "RNB done", "\tCommand")) or abs(len(got) - len(text)) > 2:
        return False
    return edit_distance(got, text, 2) <= 2


def _near(text: str, want: str, edits: int = NEAR_EDITS) -> bool:
    """`text` is `want` with at most `edits` bytes garbled, lost or added."""
    return abs(len(text) - len(want)) <= edits and edit_distance(text, want, edits) <= edits


def _check_known(line: bytes, command: str, name: str) -> None:
    """UnknownCommand if `line` says `command` is not recognized; ParseError if it names another text
    (the command was garbled on the way, which is a failed attempt, not a missing feature)."""
    m = _UNKNOWN_RE.match(line.decode("ascii", errors="replace"))
    if m is None:
        return
    if m.group(1) in (command, command.split(" ", 1)[0]):
        raise UnknownCommand(f"{name}: {command!r} not recognized")
    raise ParseError(f"{name}: console did not recognise {m.group(1)!r} (sent {command!r})")
