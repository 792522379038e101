"""Virtual time: one clock per Rig, shared by both devices, and its pacing.

`VirtualClock` counts virtual seconds since the rig was built. `Pacer` ties it
to the wall clock when the emulator runs ``speedup`` times faster than real
time (``realtime`` = speedup 1); without a pacer the rig runs in pure virtual
time, jumping to the next event whenever the host is waiting.
"""

from __future__ import annotations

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
