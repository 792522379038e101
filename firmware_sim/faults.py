"""Serial-level fault injection on one device's byte stream (pure, seeded).

What each world key (``[faults.<device>]``, docs/world.md) does on the wire:

- ``serial_drop``: each byte, in both directions, is lost with this probability.
- ``serial_corrupt``: each byte, in both directions, has one random bit flipped
  with this probability (drawn before the drop).
- ``reply_loss``: each complete line the device sends (up to ``\\n``) is never
  sent, with this probability.
- ``reply_delay_prob`` / ``reply_delay_s``: a device line is held back by
  ``reply_delay_s`` virtual seconds; everything sent after it waits behind it
  (a serial line never reorders).
- ``port_vanish``: after each line the host sends (the device receives it), the
  port disappears with this probability; ``port_return_s`` wall seconds later
  it comes back (negative: never). The transports act on it.

When ``reply_loss`` or ``reply_delay_prob`` is non-zero, device output is
released line by line (an unterminated partial line waits for its ``\\n``).
Times passed in are the rig's virtual seconds.

Every draw is keyed by what the byte or line is, not by how many draws came before it: a
line's key is (the device's entropy, the direction, the context the line starts in, the
line's number in that context), a byte's is (its line's key, its offset in the line). The
context is what the rig says it is (``SerialFaults.context``; the emulator gives the gantry's
position, and for the Droplet the measurement request at that position too). So the faults
do not depend on how a transport cut the stream into reads, and a rig restarted on the same
seed that is sent the same lines in the same context meets the same faults
(docs/reliability.md).
"""

from __future__ import annotations

from collections import deque
from typing import Callable, Iterable, Mapping

import numpy as np

SERIAL_KEYS = ("serial_drop", "serial_corrupt", "reply_delay_prob", "reply_delay_s",
               "reply_loss", "port_vanish", "port_return_s")
GANTRY_KEYS = SERIAL_KEYS + ("missed_steps", "missed_steps_mm", "limit_hit")
DEVICES = ("gantry", "droplet")


def parse_fault_overrides(items: Iterable[str] | Mapping[str, float] | None) -> dict[str, float]:
    """``["droplet.serial_corrupt=1e-3", ...]`` (or a mapping) -> dotted world
    override paths ``{"faults.droplet.serial_corrupt": 0.001}``.

    Raises ValueError naming the bad item; ranges are checked by the World.
    """
    if items is None:
        return {}
    pairs: list[tuple[str, object]] = []
    if isinstance(items, Mapping):
        pairs = list(items.items())
    else:
        for item in items:
            key, sep, value = str(item).partition("=")
            if not sep:
                raise ValueError(f"--fault {item!r}: expected DEVICE.KEY=VALUE")
            pairs.append((key.strip(), value.strip()))
    out: dict[str, float] = {}
    for key, value in pairs:
        key = key[len("faults."):] if key.startswith("faults.") else key
        device, _, name = key.partition(".")
        if device not in DEVICES:
            raise ValueError(f"--fault {key}: device must be one of {', '.join(DEVICES)}")
        allowed = GANTRY_KEYS if device == "gantry" else SERIAL_KEYS
        if name not in allowed:
            raise ValueError(f"--fault {key}: unknown key {name!r} (one of {', '.join(allowed)})")
        try:
            out[f"faults.{device}.{name}"] = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"--fault {key}: value must be a number, got {value!r}") from None
    return out


_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_LINE_LANE = 1 << 40              # offsets of the per-line draws: past any byte of a line
LANE_CORRUPT, LANE_BIT, LANE_DROP = 0, 1, 2
LINE_LOSS, LINE_DELAY, LINE_VANISH = 0, 1, 2


def _hash(bases: np.ndarray, offs: np.ndarray, lane: int) -> np.ndarray:
    """SplitMix64 of (line key, 4 * offset + lane): 64 random bits per (byte, lane)."""
    with np.errstate(over="ignore"):
        z = bases + (offs * np.uint64(4) + np.uint64(lane + 1)) * _GAMMA
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def uniforms(bases: np.ndarray, offs: np.ndarray, lane: int) -> np.ndarray:
    """Uniform [0, 1) draws, one per (line key, offset), independent across lanes."""
    return (_hash(bases, offs, lane) >> np.uint64(11)).astype(np.float64) * 2.0 ** -53


def line_uniform(base, lane: int) -> float:
    """One uniform [0, 1) draw of a whole line (loss, delay, the port vanishing after it)."""
    return float(uniforms(np.array([base], dtype=np.uint64),
                          np.array([_LINE_LANE], dtype=np.uint64), lane)[0])


def line_key(entropy: list[int], direction: int, ctx: tuple[int, ...], line: int) -> np.uint64:
    return np.random.SeedSequence([*entropy, direction, *ctx, line]).generate_state(1, np.uint64)[0]


class _Tagger:
    """Names each byte of one direction by what it is: (its line's key, its offset in the
    line). Lines are numbered per context; a context met again goes on numbering where it
    stopped (a gantry that homes and comes back meets new faults, not the same ones again)."""

    def __init__(self, entropy: list[int], direction: int):
        self._entropy = entropy
        self._direction = direction
        self._lines: dict[tuple[int, ...], int] = {}
        self._off = 0
        self._base = np.uint64(0)

    def tag(self, data: bytes, ctx: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(line keys, offsets) of ``data``'s bytes, as uint64 arrays."""
        n = len(data)
        bases = np.empty(n, dtype=np.uint64)
        offs = np.empty(n, dtype=np.uint64)
        ends = np.flatnonzero(np.frombuffer(data, dtype=np.uint8) == 0x0A)
        start = 0
        for stop in [*(int(e) + 1 for e in ends), n]:
            if stop <= start:
                continue
            if self._off == 0:                     # a line starts: its key
                line = self._lines.get(ctx, 0)
                self._lines[ctx] = line + 1
                self._base = line_key(self._entropy, self._direction, ctx, line)
            bases[start:stop] = self._base
            offs[start:stop] = np.arange(self._off, self._off + stop - start, dtype=np.uint64)
            self._off = 0 if data[stop - 1] == 0x0A else self._off + stop - start
            start = stop
        return bases, offs

    def line_break(self) -> None:
        """What was in flight is gone: the next byte starts a line."""
        self._off = 0


class _Bytes:
    """Bytes with their tags."""

    __slots__ = ("data", "bases", "offs")

    def __init__(self, data: bytes = b"", bases=None, offs=None):
        self.data = bytes(data)
        self.bases = np.empty(0, np.uint64) if bases is None else bases
        self.offs = np.empty(0, np.uint64) if offs is None else offs

    @staticmethod
    def join(parts) -> "_Bytes":
        parts = list(parts)
        if len(parts) == 1:
            return parts[0]
        return _Bytes(b"".join(p.data for p in parts), np.concatenate([p.bases for p in parts]),
                      np.concatenate([p.offs for p in parts]))

    def split(self, i: int) -> tuple["_Bytes", "_Bytes"]:
        return (_Bytes(self.data[:i], self.bases[:i], self.offs[:i]),
                _Bytes(self.data[i:], self.bases[i:], self.offs[i:]))


class SerialFaults:
    """Faults on one device's serial line. ``spec``: any object with the
    SERIAL_KEYS attributes (the world's DeviceFaults); ``rng``: numpy Generator (the
    device's entropy is drawn from it once); ``context``: callable giving the context of
    the bytes passing now, a tuple of non-negative ints (default: one context)."""

    def __init__(self, spec, rng: np.random.Generator,
                 context: Callable[[], tuple[int, ...]] | None = None):
        self.drop = float(spec.serial_drop)
        self.corrupt = float(spec.serial_corrupt)
        self.delay_prob = float(spec.reply_delay_prob)
        self.delay_s = float(spec.reply_delay_s)
        self.loss = float(spec.reply_loss)
        self.vanish = float(spec.port_vanish)
        ret = float(spec.port_return_s)
        #: wall seconds until a vanished port returns; None = never
        self.return_s: float | None = ret if ret >= 0.0 else None
        self.context: Callable[[], tuple[int, ...]] = context or (lambda: ())
        entropy = [int(v) for v in rng.integers(0, 1 << 32, 4)]
        self._in = _Tagger(entropy, 0)
        self._out = _Tagger(entropy, 1)
        self._lines = self.delay_prob > 0.0 or self.loss > 0.0
        #: any fault on: bytes are tagged (a clean line needs no keys)
        self._active = self._lines or self.drop > 0.0 or self.corrupt > 0.0 or self.vanish > 0.0
        self._partial: list[_Bytes] = []
        self._queue: deque[tuple[float, _Bytes]] = deque()
        self._ready: list[_Bytes] = []

    # -- host -> device
    def inbound(self, data: bytes) -> tuple[bytes, bool]:
        """Bytes from the host -> (bytes the device receives, port vanishes now)."""
        if not data:
            return b"", False
        if not self._active:
            return bytes(data), False
        got = self._mangle(_Bytes(data, *self._in.tag(bytes(data), self.context())))
        if self.vanish > 0.0:
            start = 0
            while True:
                i = got.data.find(b"\n", start)
                if i < 0:
                    break
                if line_uniform(got.bases[i], LINE_VANISH) < self.vanish:
                    return got.data[:i + 1], True
                start = i + 1
        return got.data, False

    # -- device -> host
    def outbound(self, data: bytes, now: float) -> None:
        """Queue what the device sent at virtual time ``now``."""
        if not data:
            return
        chunk = _Bytes(data, *self._out.tag(bytes(data), self.context())) if self._active \
            else _Bytes(data)
        if not self._lines:
            if self._queue:
                self._queue.append((self._queue[-1][0], chunk))
            else:
                self._ready.append(chunk)
            return
        self._partial.append(chunk)
        rest = _Bytes.join(self._partial)
        self._partial = []
        while True:
            i = rest.data.find(b"\n")
            if i < 0:
                if rest.data:
                    self._partial = [rest]
                return
            line, rest = rest.split(i + 1)
            key = line.bases[-1]
            if self.loss > 0.0 and line_uniform(key, LINE_LOSS) < self.loss:
                continue
            t = now
            if self.delay_prob > 0.0 and line_uniform(key, LINE_DELAY) < self.delay_prob:
                t = now + self.delay_s
            if self._queue:
                t = max(t, self._queue[-1][0])
            if t <= now and not self._queue:
                self._ready.append(line)
            else:
                self._queue.append((t, line))

    def release(self, now: float) -> bytes:
        """Bytes due on the wire by virtual time ``now`` (after byte faults)."""
        while self._queue and self._queue[0][0] <= now + 1e-12:
            self._ready.append(self._queue.popleft()[1])
        if not self._ready:
            return b""
        out = _Bytes.join(self._ready)
        self._ready = []
        return self._mangle(out).data

    def has_ready(self, now: float) -> bool:
        return bool(self._ready) or bool(self._queue and self._queue[0][0] <= now + 1e-12)

    def next_release(self, now: float) -> float | None:
        """Virtual seconds until held-back output is due; None if none is held
        (output already due counts as ready, not as a future event)."""
        while self._queue and self._queue[0][0] <= now + 1e-12:
            self._ready.append(self._queue.popleft()[1])
        if not self._queue:
            return None
        return self._queue[0][0] - now

    def clear(self) -> None:
        """Drop everything in flight (the port went away)."""
        self._partial = []
        self._queue.clear()
        self._ready = []
        self._in.line_break()
        self._out.line_break()

    def _mangle(self, b: _Bytes) -> _Bytes:
        if not b.data or (self.drop <= 0.0 and self.corrupt <= 0.0):
            return b
        arr = np.frombuffer(b.data, dtype=np.uint8).copy()
        bases, offs = b.bases, b.offs
        if self.corrupt > 0.0:
            hit = uniforms(bases, offs, LANE_CORRUPT) < self.corrupt
            if hit.any():
                bits = (_hash(bases[hit], offs[hit], LANE_BIT) & np.uint64(7)).astype(np.uint8)
                arr[hit] ^= np.left_shift(np.uint8(1), bits)
        if self.drop > 0.0:
            keep = uniforms(bases, offs, LANE_DROP) >= self.drop
            arr, bases, offs = arr[keep], bases[keep], offs[keep]
        return _Bytes(arr.tobytes(), bases, offs)
