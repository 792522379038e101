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
"""

from __future__ import annotations

from collections import deque
from typing import Iterable, Mapping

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


class SerialFaults:
    """Faults on one device's serial line. ``spec``: any object with the
    SERIAL_KEYS attributes (the world's DeviceFaults); ``rng``: numpy Generator."""

    def __init__(self, spec, rng: np.random.Generator):
        self.drop = float(spec.serial_drop)
        self.corrupt = float(spec.serial_corrupt)
        self.delay_prob = float(spec.reply_delay_prob)
        self.delay_s = float(spec.reply_delay_s)
        self.loss = float(spec.reply_loss)
        self.vanish = float(spec.port_vanish)
        ret = float(spec.port_return_s)
        #: wall seconds until a vanished port returns; None = never
        self.return_s: float | None = ret if ret >= 0.0 else None
        self._rng = rng
        self._lines = self.delay_prob > 0.0 or self.loss > 0.0
        self._partial = bytearray()
        self._queue: deque[tuple[float, bytes]] = deque()
        self._ready = bytearray()

    # -- host -> device
    def inbound(self, data: bytes) -> tuple[bytes, bool]:
        """Bytes from the host -> (bytes the device receives, port vanishes now)."""
        data = self._mangle(data)
        if self.vanish > 0.0 and data:
            start = 0
            while True:
                i = data.find(b"\n", start)
                if i < 0:
                    break
                if self._rng.random() < self.vanish:
                    return data[:i + 1], True
                start = i + 1
        return data, False

    # -- device -> host
    def outbound(self, data: bytes, now: float) -> None:
        """Queue what the device sent at virtual time ``now``."""
        if not data:
            return
        if not self._lines:
            if self._queue:
                self._queue.append((self._queue[-1][0], bytes(data)))
            else:
                self._ready += data
            return
        self._partial += data
        while True:
            i = self._partial.find(b"\n")
            if i < 0:
                return
            line = bytes(self._partial[:i + 1])
            del self._partial[:i + 1]
            if self.loss > 0.0 and self._rng.random() < self.loss:
                continue
            t = now
            if self.delay_prob > 0.0 and self._rng.random() < self.delay_prob:
                t = now + self.delay_s
            if self._queue:
                t = max(t, self._queue[-1][0])
            if t <= now and not self._queue:
                self._ready += line
            else:
                self._queue.append((t, line))

    def release(self, now: float) -> bytes:
        """Bytes due on the wire by virtual time ``now`` (after byte faults)."""
        while self._queue and self._queue[0][0] <= now + 1e-12:
            self._ready += self._queue.popleft()[1]
        if not self._ready:
            return b""
        out = bytes(self._ready)
        self._ready.clear()
        return self._mangle(out)

    def has_ready(self, now: float) -> bool:
        return bool(self._ready) or bool(self._queue and self._queue[0][0] <= now + 1e-12)

    def next_release(self, now: float) -> float | None:
        """Virtual seconds until held-back output is due; None if none is held
        (output already due counts as ready, not as a future event)."""
        while self._queue and self._queue[0][0] <= now + 1e-12:
            self._ready += self._queue.popleft()[1]
        if not self._queue:
            return None
        return self._queue[0][0] - now

    def clear(self) -> None:
        """Drop everything in flight (the port went away)."""
        self._partial.clear()
        self._queue.clear()
        self._ready.clear()

    def _mangle(self, data: bytes) -> bytes:
        if not data or (self.drop <= 0.0 and self.corrupt <= 0.0):
            return data
        arr = np.frombuffer(data, dtype=np.uint8).copy()
        n = arr.size
        if self.corrupt > 0.0:
            hit = self._rng.random(n) < self.corrupt
            k = int(hit.sum())
            if k:
                arr[hit] ^= (np.uint8(1) << self._rng.integers(0, 8, k).astype(np.uint8))
        if self.drop > 0.0:
            arr = arr[self._rng.random(n) >= self.drop]
        return arr.tobytes()
