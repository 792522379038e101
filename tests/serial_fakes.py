"""A fake serial port for recorded (sent, reply) exchanges, pymeasure ``expected_protocol`` style."""

from __future__ import annotations

import contextlib
import time

from rig.link import Link


class FakePort:
    """A pyserial-like port that checks writes against expected (sent, reply) pairs.

    A pair (None, reply) is output the device sends unprompted (after the pair before it).
    """

    def __init__(self, pairs):
        self.pairs = list(pairs)
        self.out = bytearray()
        self.pending = bytearray()
        self.written = bytearray()
        self.times: list[float] = []   # time.monotonic() of each write
        self.closed = False
        self._release()

    def _release(self):
        while self.pairs and self.pairs[0][0] is None:
            self.out += self.pairs.pop(0)[1] or b""

    def write(self, data: bytes) -> int:
        self.times.append(time.monotonic())
        self.written += data
        self.pending += data
        while self.pending:
            assert self.pairs, f"unexpected write {bytes(self.pending)!r} (no more pairs)"
            want = self.pairs[0][0]
            if self.pending.startswith(want):
                del self.pending[:len(want)]
                self.out += self.pairs.pop(0)[1] or b""
                self._release()
            else:
                assert want.startswith(bytes(self.pending)), \
                    f"wrote {bytes(self.pending)!r}, expected {want!r}"
                break
        return len(data)

    @property
    def in_waiting(self) -> int:
        return len(self.out)

    def read(self, n: int = 1) -> bytes:
        data = bytes(self.out[:n])
        del self.out[:n]
        return data

    def close(self):
        self.closed = True


@contextlib.contextmanager
def expected_protocol(cls, pairs, **kwargs):
    """Yield `cls(Link(fake port), **kwargs)`; assert every pair was used and nothing else sent."""
    port = FakePort(pairs)
    link = Link("fake", opener=lambda spec: port, name="fake")
    yield cls(link, **kwargs)
    assert not port.pending, f"partial write left: {bytes(port.pending)!r}"
    assert not port.pairs, f"pairs never exchanged: {port.pairs}"
