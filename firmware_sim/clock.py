"""Virtual time: one clock per Rig, shared by both devices, and its pacing.

`VirtualClock` counts virtual seconds since the rig was built. `Pacer` ties it
to the wall clock when the emulator runs ``speedup`` times faster than real
time (``realtime`` = speedup 1); without a pacer the rig runs in pure virtual
time, jumping to the next event whenever the host is waiting.
"""

from __future__ import annotations

import os
import struct
import time


class VirtualClock:
    """Virtual seconds (float) since construction; only moves forward."""

    __slots__ = ("now",)

    def __init__(self) -> None:
        self.now = 0.0

    def advance(self, dt: float) -> float:
        """Move forward by ``dt`` >= 0 virtual seconds; returns the new time."""
        if dt < 0.0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        self.now += dt
        return self.now


class Pacer:
    """Virtual time = ``speedup`` x wall seconds since the first call.

    ``wall`` is the wall-clock source (seconds); tests may pass a fake one.
    """

    def __init__(self, speedup: float, wall=time.monotonic) -> None:
        if not 0.0 < speedup < float("inf"):
            raise ValueError(f"speedup must be > 0 and finite, got {speedup} (no pacer is virtual time)")
        self.speedup = float(speedup)
        self._wall = wall
        self._anchor_wall: float | None = None
        self._anchor_virtual = 0.0

    def target(self, virtual_now: float) -> float:
        """The virtual time the rig should have reached by now."""
        w = self._wall()
        if self._anchor_wall is None:
            self._anchor_wall, self._anchor_virtual = w, virtual_now
        return self._anchor_virtual + (w - self._anchor_wall) * self.speedup

    def wall_seconds(self, virtual_dt: float) -> float:
        """Wall seconds that ``virtual_dt`` virtual seconds take."""
        return max(virtual_dt, 0.0) / self.speedup


CLOCK_FILE = "clock"        # beside the port symlinks: the rig's virtual seconds, float64 LE


class ClockFile:
    """The rig's virtual time published as 8 bytes (float64, little-endian) in a file
    beside the port symlinks, rewritten in place (an mmap) whenever the server hands
    output to the ports, so a host that has just read a line finds a time at least that
    late. It is the lab's clock, not the world's truth: on real hardware the host uses
    the wall clock. ``EmulatorHandle.clock()`` reads it."""

    def __init__(self, path: str):
        import mmap
        self.path = path
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, b"\0" * 8)
            self._map = mmap.mmap(fd, 8)
        finally:
            os.close(fd)

    def write(self, now: float) -> None:
        struct.pack_into("<d", self._map, 0, now)

    def close(self) -> None:
        """Unmap and remove the file (this server wrote it)."""
        try:
            self._map.close()
        finally:
            try:
                os.unlink(self.path)
            except OSError:
                pass


def read_clock_file(path: str) -> float | None:
    """The virtual seconds in a ``ClockFile``, or None if there is none (yet)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(8)
    except OSError:
        return None
    return struct.unpack("<d", data)[0] if len(data) == 8 else None
