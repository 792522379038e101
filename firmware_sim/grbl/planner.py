"""The planner (``planner.c``): blocks of straight moves and their speed profiles.

Each block runs a trapezoidal profile along its straight line in (X, Y, Z), as
GRBL plans it: the nominal speed and the acceleration are the largest that keep
every axis within its own $11x / $12x limit, the nominal speed scaled by the
feed or rapid override. Blocks start and end at rest (exact stop; GRBL's
junction blending is not modelled: docs/protocol.md).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from .config import BLOCK_BUFFER_SIZE, N_AXIS


def lround(x: float) -> int:
    """C lround: half away from zero (GRBL converts targets to steps with it)."""
    return int(x + 0.5) if x >= 0.0 else -int(0.5 - x)


class Ramp:
    """Speed profile along a block: phases of constant acceleration.

    ``s0`` (units along the block) and ``v0`` (units/s) at t = 0; phases are
    (duration s, acceleration units/s^2).
    """

    __slots__ = ("s0", "v0", "phases", "duration")

    def __init__(self, s0: float, v0: float, phases):
        self.s0 = s0
        self.v0 = v0
        self.phases = [(d, a) for d, a in phases if d > 0.0]
        self.duration = sum(d for d, _ in self.phases)

    @classmethod
    def trapezoid(cls, s0: float, length: float, vmax: float, accel: float) -> "Ramp":
        """From rest over ``length`` units back to rest."""
        d_acc = vmax * vmax / (2.0 * accel)
        if 2.0 * d_acc >= length:
            vp = math.sqrt(accel * length)
            ta = vp / accel
            return cls(s0, 0.0, [(ta, accel), (ta, -accel)])
        ta = vmax / accel
        return cls(s0, 0.0, [(ta, accel), ((length - 2.0 * d_acc) / vmax, 0.0), (ta, -accel)])

    @classmethod
    def replan(cls, s0: float, v0: float, length: float, vmax: float, accel: float) -> "Ramp":
        """From speed ``v0`` at ``s0`` to rest at ``s0 + length`` with a new nominal
        speed ``vmax`` (an override changed it mid-block)."""
        if v0 <= 0.0:
            return cls.trapezoid(s0, length, vmax, accel) if length > 1e-12 else cls(s0, 0.0, [])
        d_stop = v0 * v0 / (2.0 * accel)
        if d_stop >= length:
            return cls(s0, v0, [(v0 / accel, -accel)])
        if v0 > vmax:
            d1 = (v0 * v0 - vmax * vmax) / (2.0 * accel)
            d3 = vmax * vmax / (2.0 * accel)
            return cls(s0, v0, [((v0 - vmax) / accel, -accel),
                                ((length - d1 - d3) / vmax, 0.0), (vmax / accel, -accel)])
        vp = min(vmax, math.sqrt(accel * length + 0.5 * v0 * v0))
        d1 = (vp * vp - v0 * v0) / (2.0 * accel)
        d3 = vp * vp / (2.0 * accel)
        return cls(s0, v0, [((vp - v0) / accel, accel), (max(length - d1 - d3, 0.0) / vp, 0.0),
                            (vp / accel, -accel)])

    @classmethod
    def stop(cls, s0: float, v0: float, accel: float) -> "Ramp":
        """Decelerate from ``v0`` to rest (a feed hold)."""
        return cls(s0, v0, [(v0 / accel, -accel)])

    def state(self, t: float) -> tuple[float, float]:
        """(position along the block, speed) at ``t`` s."""
        s, v = self.s0, self.v0
        for d, a in self.phases:
            if t <= d:
                return s + v * t + 0.5 * a * t * t, max(v + a * t, 0.0)
            s += v * d + 0.5 * a * d * d
            v += a * d
            t -= d
        return s, 0.0

    def time_at(self, target: float) -> float | None:
        """Seconds from t = 0 until s reaches ``target``; None if it never does."""
        s, v, t0 = self.s0, self.v0, 0.0
        for d, a in self.phases:
            s_end = s + v * d + 0.5 * a * d * d
            if target <= s_end + 1e-12:
                ds = target - s
                if ds <= 0.0:
                    return t0
                root = math.sqrt(max(v * v + 2.0 * a * ds, 0.0))
                if v + root <= 0.0:
                    return t0 + d
                return t0 + min(2.0 * ds / (v + root), d)
            s, v, t0 = s_end, v + a * d, t0 + d
        return None


@dataclass
class Block:
    """plan_block_t: one straight move from ``start`` to ``target`` steps.

    ``programmed`` units/s (the feed, or the rapid rate); ``rapid_rate`` the
    fastest the axes allow along it; ``rapid``: G0-type (rapid override),
    ``no_feed_override``: jog and probe moves. ``miss`` and ``spurious_f``
    are the physical faults drawn for it (firmware_sim.grbl.axes).
    """

    start: tuple[int, int, int]
    target: tuple[int, int, int]
    length: float
    programmed: float
    rapid_rate: float
    accel: float
    rapid: bool
    jog: bool
    no_feed_override: bool
    miss: tuple[float, float, float]
    spurious_f: float | None

    def nominal_speed(self, f_override: int, r_override: int) -> float:
        """plan_compute_profile_nominal_speed (units/s)."""
        v = self.programmed
        if self.rapid:
            v *= r_override * 0.01
        elif not self.no_feed_override:
            v *= f_override * 0.01
        return min(v, self.rapid_rate)


class Planner:
    """The block buffer (BLOCK_BUFFER_SIZE - 1 usable) and the planner position (steps)."""

    size = BLOCK_BUFFER_SIZE - 1

    def __init__(self) -> None:
        self.blocks: deque[Block] = deque()
        self.position = [0] * N_AXIS

    def available(self) -> int:
        """plan_get_block_buffer_available (the first number of Bf:)."""
        return self.size - len(self.blocks)

    def full(self) -> bool:
        return len(self.blocks) >= self.size

    def reset(self) -> None:
        self.blocks.clear()

    def sync_position(self, steps) -> None:
        self.position = list(steps)

    def block_for(self, target, settings, *, feed: float | None, inverse_time: bool = False):
        """plan_buffer_line's geometry: the block to ``target`` (machine units) from the
        planner position, or None when it has no steps. ``feed`` units/min (None: rapid)."""
        spu = settings.steps_per_mm
        tsteps = (lround(target[0] * spu[0]), lround(target[1] * spu[1]), lround(target[2] * spu[2]))
        start = tuple(self.position)
        delta = [(tsteps[i] - start[i]) / spu[i] for i in range(N_AXIS)]
        length = math.sqrt(sum(d * d for d in delta))
        if tsteps == start or length == 0.0:
            return None
        rapid_rate = math.inf
        accel = math.inf
        for i in range(N_AXIS):
            u = abs(delta[i]) / length
            if u > 0.0:
                rapid_rate = min(rapid_rate, settings.max_rate[i] / 60.0 / u)
                accel = min(accel, settings.acceleration[i] / u)
        if feed is None:
            programmed = rapid_rate
        elif inverse_time:
            programmed = feed * length / 60.0
        else:
            programmed = feed / 60.0
        return tsteps, start, length, programmed, rapid_rate, accel
