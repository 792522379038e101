"""The 264557f console's result line: its strict parser, its formatter and its checks.

``parse_result_line`` turns

    {Range-> %f,Bearing-> %f,Heading-> %f,ID-> %u,\\[Lambda]->{{b00,...,b05},...,{b50,...,b55}}}

into an ``RnbResult`` or raises ``ParseError``, never a silently accepted corrupt matrix: exactly
n*n entries 0..255 without leading zeros, the braces and commas exactly, and %f numbers (digits,
a point, digits; or printf's own ``nan``/``inf``, which the 2013 estimate prints when its square
root fails: the matrix is still good). The firmware prints the matrix ``[emitter][sensor]``;
the parser transposes it into ``L[sensor, emitter]`` (docs/architecture.md, Conventions), here
and nowhere else. ``printed_angles_agree`` checks the printed bearing and heading against what
the 2013 firmware computes from the printed matrix (``droplet_firmware.range_algorithms``).
Checksum mode (``rnb_ck 1``, an extension): the line ends `` *XXXXXXXX``, the CRC-32 (zlib) of
the bytes before `` *`` in upper-case hex (``crc_suffix``, ``strip_checksum``).
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

import numpy as np

from analysis.platform import wrap_angle
from droplet_firmware import range_algorithms

# The printed bearing and heading are a function of the printed matrix
# (droplet_firmware.range_algorithms computes them as the robot does, on its six directions);
# a line where they disagree was corrupted on the way.
ESTIMATE_TOL_DEG = 5e-4       # the AVR's libm and printf's 8 digits against ours: < 1e-5 deg
# the printed range against ours: float32 against the emulator's float64 differ by < 1e-7
# relative; %f rounds to 5e-7 cm
RANGE_TOL_REL, RANGE_TOL_CM = 2e-7, 1e-6

# printf %f: digits with a decimal point, or the non-finite tokens it prints (the 2013
# estimate is NaN when A^-1 takes the root of a negative number: the matrix is still good)
_FLOAT = r"(-?(?:0|[1-9][0-9]*)\.[0-9]+|-?nan|-?inf)"
_UINT = r"(0|[1-9][0-9]*)"
_BYTE = r"(?:0|[1-9][0-9]{0,2})"
_HEAD_RE = re.compile(
    r"\{Range-> " + _FLOAT + r",Bearing-> " + _FLOAT + r",Heading-> " + _FLOAT
    + r",ID-> " + _UINT + r",\\\[Lambda\]->\{\{(.*)\}\}\}\Z", re.S)
CHECKSUM_RE = re.compile(rb" \*([0-9A-F]{8})\Z")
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

class ParseError(ValueError):
    """A console line that is not exactly what the protocol says (corrupt or truncated).
    ``noise``: the line has a result line's shape (``line_noise``): damaged on the wire, not
    another protocol."""

    noise: bool = False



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
    m = CHECKSUM_RE.search(line)
    if m is None:
        raise ParseError(f"missing checksum in {line[:80]!r}")
    body = line[:m.start()]
    if crc_suffix(body)[2:] != m.group(1):
        raise ParseError(f"checksum mismatch in {line[:80]!r}")
    return body


def line_noise(raw: bytes, n: int, checksum: bool) -> bool:
    """Whether a rejected result line has the shape of an n x n result line, so that line
    noise (a flipped, lost or doubled byte) explains it, not another protocol. With checksums:
    the checksum is there and wrong, or a damaged checksum tail (`` *`` in the last 12 bytes);
    a line with none is the checksums-off protocol. Without: the line's commas, which
    separate the header's four values and the n^2 entries (n^2 + 3 of them), are within two
    (or a tenth) of that count; another matrix size, a wrong baud rate's garbage or another
    console's text are not."""
    if checksum:
        if CHECKSUM_RE.search(raw):
            return True
        return b" *" in raw[-12:]
    want = n * n + 3
    return abs(raw.count(b",") - want) <= max(2, want // 10)


def parse_result_line(line: bytes | str, n: int = 6, checksum: bool = False) -> RnbResult:
    """Parse one result line (no terminator) strictly into an RnbResult with L[sensor, emitter].

    With `checksum`, the line must end with a valid `` *XXXXXXXX``. A ParseError says whether
    the line has a result line's shape (``noise``, ``line_noise``).
    """
    try:
        return _parse_result_line(line, n, checksum)
    except ParseError as exc:
        raw = line.encode("ascii", errors="replace") if isinstance(line, str) else bytes(line)
        exc.noise = line_noise(raw, n, checksum)
        raise


def _parse_result_line(line: bytes | str, n: int, checksum: bool) -> RnbResult:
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


def format_result_line(L: np.ndarray, range_cm: float, bearing_deg: float | None,
                       heading_deg: float | None, tx_id: int, checksum: bool = False) -> bytes:
    """The firmware's result line for L[sensor, emitter] (printed [emitter][sensor]); for tests and
    docs. A bearing or heading of None is the one the 2013 firmware computes from L."""
    fb, fh = firmware_angles_deg(L)
    bearing_deg = fb if bearing_deg is None else bearing_deg
    heading_deg = fh if heading_deg is None else heading_deg
    rows = ",".join("{" + ",".join(str(int(v)) for v in L[:, e]) + "}" for e in range(L.shape[1]))
    body = (f"{{Range-> {range_cm:f},Bearing-> {bearing_deg:f},Heading-> {heading_deg:f},"
            f"ID-> {tx_id:d},\\[Lambda]->{{{rows}}}}}").encode("ascii")
    return body + crc_suffix(body) if checksum else body


def firmware_angles_deg(L: np.ndarray) -> tuple[float, float]:
    """(bearing, heading) in degrees as a 264557f result line prints them for L[sensor, emitter]
    (``droplet_firmware.range_algorithms``: uint8 totals, the firmware's basis table, float32)."""
    return range_algorithms.angles_deg(L)


def printed_angles_agree(res: RnbResult) -> bool:
    """The printed bearing and heading are what the 2013 firmware computes from the printed
    matrix: a corrupted digit anywhere in the line shows up as a disagreement (all but an
    entry whose sensor and emitter both point along the bearings, to within the tolerance)."""
    b, h = firmware_angles_deg(res.L)
    return (abs(wrap_angle(res.bearing_deg - b, half_turn=180.0)) <= ESTIMATE_TOL_DEG
            and abs(wrap_angle(res.heading_deg - h, half_turn=180.0)) <= ESTIMATE_TOL_DEG)


def firmware_range_cm(L: np.ndarray, power: int) -> float:
    """The range a 264557f result line prints for L[sensor, emitter] measured at the power byte
    `power` (``droplet_firmware.range_algorithms``: NaN where the firmware's is undefined)."""
    r = range_algorithms.run(range_algorithms.matrix_bytes(L), int(power) & 0xFF)
    return float(r.range_cm)


def ranges_agree(printed: float | np.ndarray, computed: float | np.ndarray) -> np.ndarray:
    """Whether printed ranges are the computed ones (both NaN counts as agreeing: the firmware
    prints nan when its estimate is undefined)."""
    p, c = np.asarray(printed, dtype=float), np.asarray(computed, dtype=float)
    with np.errstate(invalid="ignore"):
        close = np.abs(p - c) <= RANGE_TOL_CM + RANGE_TOL_REL * np.abs(c)
    return close | (np.isnan(p) & np.isnan(c)) | ((p == c) & np.isinf(p))


def printed_range_agrees(res: RnbResult, power: int) -> bool:
    """The printed range is what the 2013 firmware computes from the printed matrix at
    `power`: a digit of the range flipped or lost on the wire shows up here and nowhere else."""
    return bool(ranges_agree(res.range_cm, firmware_range_cm(res.L, power)))


#: power bytes whose range the 2013 firmware computes with a model of their own; every other
#: byte shares the "no model" inverse (0)
MODELLED_POWERS = (250, 255)


def range_proves_power(res: RnbResult, power: int) -> bool:
    """Whether the printed range shows the firmware measured at `power` (250 or 255): it is
    the range the firmware computes from the printed matrix at `power`, finite, and not the
    one it computes at the other modelled power or at any unmodelled byte (the firmware's
    amplitude inverse is chosen by the power byte it ran with). A measuring command whose
    echo came back garbled is then known to have run as sent: a garbled power byte would
    have printed another range."""
    power = int(power) & 0xFF
    if power not in MODELLED_POWERS or not np.isfinite(res.range_cm):
        return False
    if not printed_range_agrees(res, power):
        return False
    others = [p for p in MODELLED_POWERS if p != power] + [0]
    return not any(bool(ranges_agree(res.range_cm, firmware_range_cm(res.L, q))) for q in others)
