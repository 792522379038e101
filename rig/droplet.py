"""The Droplet console client (2013 firmware plus the documented extensions) and its result-line parser.

The console echoes what it is sent; the client consumes the echo. The result
line of ``rnb_c`` is parsed strictly: any deviation from

    {Range-> %f,Bearing-> %f,Heading-> %f,ID-> %u,\\[Lambda]->{{b00,...,b05},...,{b50,...,b55}}}

is a ParseError, never a silently accepted corrupt matrix: exactly n*n entries
0..255 without leading zeros, the braces and commas exactly, and %f numbers
(digits, a point, digits; or printf's own ``nan``/``inf``, which the 2013
estimate prints when its square root fails: the matrix is still good, so the
estimate is kept as NaN rather than the line thrown away). The firmware prints
the matrix ``[emitter][sensor]``; ``parse_result_line`` transposes it into
``L[sensor, emitter]`` (DESIGN.md 3), here and nowhere else.

Checksum mode (``rnb_ck 1``, an extension): every result and error line ends
`` *XXXXXXXX``, the CRC-32 (zlib) of the bytes before `` *`` in upper-case hex.
A device that does not know the command (real 2013 firmware) answers
``\\tCommand ( rnb_ck 1 ) not recognized.`` and the client works without it.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from rig.link import Link, LinkTimeout

GAVE_UP = "ERROR: Gave up hearing from other droplet."
NOT_OK = "ERROR: RNB request failed. Not ok to send."

# printf %f: digits with a decimal point, or the non-finite tokens it prints (the 2013
# estimate is NaN when A^-1 takes the root of a negative number: the matrix is still good)
_FLOAT = r"(-?(?:0|[1-9][0-9]*)\.[0-9]+|-?nan|-?inf)"
_UINT = r"(0|[1-9][0-9]*)"
_BYTE = r"(?:0|[1-9][0-9]{0,2})"
_HEAD_RE = re.compile(
    r"\{Range-> " + _FLOAT + r",Bearing-> " + _FLOAT + r",Heading-> " + _FLOAT
    + r",ID-> " + _UINT + r",\\\[Lambda\]->\{\{(.*)\}\}\}\Z", re.S)
_CK_RE = re.compile(rb" \*([0-9A-F]{8})\Z")
_FAST_RE: dict[int, re.Pattern[bytes]] = {}


def _fast_re(n: int) -> re.Pattern[bytes]:
    """The whole result line for an n x n matrix as one bytes regex (the same language as the
    strict entry-by-entry parse; entries above 255 are left to that parse to reject)."""
    pat = _FAST_RE.get(n)
    if pat is None:
        row = r"\{" + ",".join([r"(0|[1-9][0-9]{0,2})"] * n) + r"\}"
        pat = re.compile((r"\{Range-> " + _FLOAT + r",Bearing-> " + _FLOAT + r",Heading-> "
                          + _FLOAT + r",ID-> " + _UINT + r",\\\[Lambda\]->\{"
                          + ",".join([row] * n) + r"\}\}\Z").encode("ascii"))
        _FAST_RE[n] = pat
    return pat
_UNKNOWN_RE = re.compile(r"^\s*Command \( (.*) \) not recognized\.\s*$")


class ParseError(ValueError):
    """A console line that is not exactly what the protocol says (corrupt or truncated)."""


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


@dataclass(frozen=True)
class RnbResult:
    """One range-and-bearing result: the firmware's estimate and L[sensor, emitter]."""

    range_cm: float
    bearing_deg: float
    heading_deg: float
    tx_id: int
    L: np.ndarray  # (n, n) int, row = RX sensor, column = TX emitter

    @property
    def peak(self) -> int:
        return int(self.L.max())


def crc_suffix(body: bytes) -> bytes:
    """The `` *XXXXXXXX`` checksum suffix for a line body."""
    return b" *%08X" % (zlib.crc32(body) & 0xFFFFFFFF)


def strip_checksum(line: bytes) -> bytes:
    """Verify and remove the `` *XXXXXXXX`` suffix; ParseError if missing or wrong."""
    m = _CK_RE.search(line)
    if m is None:
        raise ParseError(f"missing checksum in {line[:80]!r}")
    body = line[:m.start()]
    if crc_suffix(body)[2:] != m.group(1):
        raise ParseError(f"checksum mismatch in {line[:80]!r}")
    return body


def parse_result_line(line: bytes | str, n: int = 6, checksum: bool = False) -> RnbResult:
    """Parse one result line (no terminator) strictly into an RnbResult with L[sensor, emitter].

    With `checksum`, the line must end with a valid `` *XXXXXXXX``.
    """
    if isinstance(line, str):
        try:
            raw = line.encode("ascii")
        except UnicodeEncodeError:
            raise ParseError(f"non-ASCII characters in {line[:80]!r}") from None
    else:
        raw = bytes(line)
    if checksum:
        raw = strip_checksum(raw)
    m = _fast_re(n).fullmatch(raw)   # one regex for the whole well-formed line
    if m is not None:
        g = m.groups()
        vals = list(map(int, g[4:]))
        if max(vals) <= 255:
            mat = np.array(vals, dtype=np.int64).reshape(n, n)
            return RnbResult(range_cm=float(g[0]), bearing_deg=float(g[1]),
                             heading_deg=float(g[2]), tx_id=int(g[3]), L=mat.T.copy())
    # the strict path, entry by entry, names what is wrong
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise ParseError(f"non-ASCII bytes in {raw[:80]!r}") from None
    m = _HEAD_RE.fullmatch(text)
    if m is None:
        raise ParseError(f"not a result line: {text[:80]!r}")
    r, b, h = (float(m.group(k)) for k in (1, 2, 3))
    tx_id = int(m.group(4))
    body = m.group(5)
    rows = body.split("},{")
    if len(rows) != n:
        raise ParseError(f"expected {n} matrix rows, got {len(rows)}")
    byte_re = re.compile(_BYTE)
    mat = np.empty((n, n), dtype=np.int64)
    for e, row in enumerate(rows):
        cells = row.split(",")
        if len(cells) != n:
            raise ParseError(f"matrix row {e} has {len(cells)} entries, expected {n}")
        for s, c in enumerate(cells):
            if not byte_re.fullmatch(c):
                raise ParseError(f"bad matrix entry {c!r} in row {e}")
            v = int(c)
            if v > 255:
                raise ParseError(f"matrix entry {v} out of 0..255 in row {e}")
            mat[e, s] = v
    return RnbResult(range_cm=r, bearing_deg=b, heading_deg=h, tx_id=tx_id, L=mat.T.copy())


def format_result_line(L: np.ndarray, range_cm: float, bearing_deg: float, heading_deg: float,
                       tx_id: int, checksum: bool = False) -> bytes:
    """The firmware's result line for L[sensor, emitter] (printed [emitter][sensor]); for tests and docs."""
    rows = ",".join("{" + ",".join(str(int(v)) for v in L[:, e]) + "}" for e in range(L.shape[1]))
    body = (f"{{Range-> {range_cm:f},Bearing-> {bearing_deg:f},Heading-> {heading_deg:f},"
            f"ID-> {tx_id:d},\\[Lambda]->{{{rows}}}}}").encode("ascii")
    return body + crc_suffix(body) if checksum else body


def _expect(reply: str, pattern: str, command: str) -> re.Match:
    """`reply` fully matched by `pattern`; a ParseError naming `command` when it is not."""
    m = re.fullmatch(pattern, reply)
    if m is None:
        raise ParseError(f"unexpected reply to {command}: {reply!r}")
    return m


class DropletClient:
    """Talks to the RX Droplet's console over a Link (wall-second timeouts)."""

    def __init__(self, link: Link, n: int = 6, line_timeout: float = 1.0,
                 measure_timeout: float = 8.0):
        self.link = link
        self.n = n
        self.line_timeout = line_timeout
        self.measure_timeout = measure_timeout
        self.checksum = False
        self._has_clock: bool | None = None
        self._has_batch: bool | None = None
        self._pending: list[bytes] = []

    # -- lines -----------------------------------------------------------------
    def _readline(self, timeout: float) -> bytes:
        if self._pending:
            return self._pending.pop(0)
        return self.link.readline(timeout)

    def send(self, text: str) -> None:
        """Write one command line and consume its echo (a missing echo is tolerated)."""
        self.link.write(text.encode("ascii") + b"\n")
        try:
            line = self.link.readline(self.line_timeout)
        except LinkTimeout:
            return
        if not _is_echo(line, text):
            self._pending.append(line)

    def _reply(self, command: str, timeout: float | None = None) -> str:
        """One reply line to `command` (UnknownCommand when the console does not know it)."""
        line = self._readline(self.line_timeout if timeout is None else timeout)
        _check_known(line, command, self.link.name)
        return line.decode("ascii", errors="replace").strip()

    def query(self, command: str, timeout: float | None = None) -> str:
        """Send `command` and return its one reply line."""
        self.send(command)
        return self._reply(command, timeout)

    def resync_quick(self) -> None:
        """Discard a boot message or stale output (quiet for 0.1 s, at most 1 s)."""
        self._pending.clear()
        self.link.drain(quiet_s=0.1, max_s=1.0)

    def resync(self) -> None:
        """Discard whatever is still arriving (after a timeout or a lost reply)."""
        self._pending.clear()
        self.link.drain(quiet_s=0.3, max_s=self.measure_timeout)

    # -- identity and settings -------------------------------------------------
    def get_id(self) -> int:
        """``get_id``: this Droplet's id (``My ID is: %04X``)."""
        m = _expect(self.query("get_id"), r"My ID is: ([0-9A-Fa-f]{1,4})", "get_id")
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
        return float(m.group(1))

    def ir_read(self) -> list[int]:
        """``ir_read``: one raw ADC sample per sensor."""
        m = _expect(self.query("ir_read"), r"IR:((?: -?\d+)+)", "ir_read")
        return [int(v) for v in m.group(1).split()]

    # -- range and bearing -----------------------------------------------------
    def _outcome(self, line: bytes) -> RnbResult:
        """Parse a result or error line: RnbResult, or raise RnbFailed / ParseError."""
        body = strip_checksum(line) if self.checksum else line
        text = body.decode("ascii", errors="replace").strip()
        if text.startswith("ERROR:"):
            if text in (GAVE_UP, NOT_OK):
                raise RnbFailed(text)
            if text.startswith(("ERROR: bad argument", "ERROR: no amplitude table")):
                raise CommandRefused(f"{self.link.name}: {text}")
            raise ParseError(f"unknown error line {text[:80]!r}")
        return parse_result_line(body, n=self.n, checksum=False)

    def measure(self, power: int | None = None) -> RnbResult:
        """``rnb_c [power]``: one matrix, or RnbFailed / ParseError / LinkTimeout."""
        cmd = "rnb_c" if power is None else f"rnb_c {int(power)}"
        self.send(cmd)
        line = self._readline(self.measure_timeout)
        _check_known(line, cmd, self.link.name)
        return self._outcome(line)

    @property
    def has_batch(self) -> bool | None:
        """Whether ``rnb_n`` is known (None until tried)."""
        return self._has_batch

    def measure_batch(self, count: int, power: int | None = None
                      ) -> Iterator[RnbResult | Exception]:
        """``rnb_n <count> [power]``: yield `count` outcomes (RnbResult, RnbFailed or ParseError).

        The batch ends with ``RNB done: ok/count``, which is checked. UnknownCommand when
        the firmware lacks ``rnb_n`` (then use ``measure``); LinkTimeout mid-batch propagates.
        """
        cmd = f"rnb_n {int(count)}" + ("" if power is None else f" {int(power)}")
        self.send(cmd)
        ok = 0
        for k in range(count):
            line = self._readline(self.measure_timeout)
            if k == 0:
                try:
                    _check_known(line, cmd, self.link.name)
                except UnknownCommand:
                    self._has_batch = False
                    raise
            self._has_batch = True
            if line.startswith(b"RNB done:"):
                raise ParseError(f"batch ended after {k} of {count} lines: {line[:40]!r}")
            try:
                res = self._outcome(line)
            except (RnbFailed, ParseError) as exc:
                yield exc
                continue
            ok += 1
            yield res
        done = self._readline(self.line_timeout).decode("ascii", errors="replace").strip()
        m = re.fullmatch(r"RNB done: (\d+)/(\d+)", done)
        if m is None:
            raise ParseError(f"expected 'RNB done: {ok}/{count}', got {done[:80]!r}")
        if int(m.group(2)) != count:
            raise ParseError(f"batch summary {done!r} does not match count {count}")


def _is_echo(line: bytes, text: str) -> bool:
    """The console's echo of `text`, allowing a corrupted byte or two (same length)."""
    got = line.decode("ascii", errors="replace").strip()
    if got == text:
        return True
    return len(got) == len(text) and sum(a != b for a, b in zip(got, text)) <= 2 \
        and not got.startswith(("{", "ERROR"))


def _check_known(line: bytes, command: str, name: str) -> None:
    """UnknownCommand if `line` says `command` is not recognized; ParseError if it names another text
    (the command was garbled on the way, which is a failed attempt, not a missing feature)."""
    m = _UNKNOWN_RE.match(line.decode("ascii", errors="replace"))
    if m is None:
        return
    if m.group(1) in (command, command.split(" ", 1)[0]):
        raise UnknownCommand(f"{name}: {command!r} not recognized")
    raise ParseError(f"{name}: console did not recognise {m.group(1)!r} (sent {command!r})")
