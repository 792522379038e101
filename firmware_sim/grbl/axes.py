"""The machine GRBL drives: three stepper axes, their limit switches and the X encoder.

Not firmware: the world the controller cannot see directly. Positions are
"actual" units (mm, deg, deg) in the frame of a correctly homed machine: they
equal GRBL's machine position when no step was lost. The home switch of each
axis sits at machine 0 on a stock build (GRBL sets the position to minus the
pull-off after homing) and at +pull-off with HOMING_FORCE_SET_ORIGIN (machine 0
is the pulled-off point), the pull-off in whole steps as the planner moves it;
the far switch sits one pull-off beyond the travel.
Faults: a move of X may lose ``missed_steps_mm`` of travel (probability
``missed_steps``), any move may see a spurious limit trigger (``limit_hit``).
"""

from __future__ import annotations

import math

import numpy as np

from .config import N_AXIS
from .planner import lround


def pulled_off(pull: float, steps_per_unit: float) -> float:
    """How far (units) the homing pull-off leaves an axis from its switch: the planner's
    lround(pull-off x steps/unit) whole steps (1 deg of $27 at 400 steps a turn: 0.9 deg)."""
    return lround(pull * steps_per_unit) / steps_per_unit


class Axes:
    """Physical axes fixed at construction from the settings then in force
    (later ``$n=`` writes change only the firmware's idea of them)."""

    def __init__(self, settings, *, force_origin: bool, rng: np.random.Generator,
                 encoder_resolution_mm: float, missed_steps: float, missed_steps_mm: float,
                 limit_hit: float):
        self.rng = rng
        self.encoder_resolution_mm = float(encoder_resolution_mm)
        self.missed_steps = float(missed_steps)
        self.missed_steps_mm = float(missed_steps_mm)
        self.limit_hit = float(limit_hit)
        pull = settings.homing_pulloff
        self.spu = tuple(settings.steps_per_mm)
        # the pull-off is a planned move: lround($27 x $10x) whole steps from the switch
        self.pulled = tuple(pulled_off(pull, self.spu[i]) for i in range(N_AXIS))
        # the home switches
        self.hi = tuple(self.pulled[i] if force_origin else 0.0 for i in range(N_AXIS))
        self.lo = tuple(-(settings.max_travel[i] + pull) for i in range(N_AXIS))  # far switches
        self.steps = [0] * N_AXIS          # the step counters of a block-free machine
        # actual - steps / spu (units): at power-up the carriage rests where a homing
        # cycle leaves it, one pull-off from the home switch, and the counters read 0
        self.offset = [self.hi[i] - self.pulled[i] for i in range(N_AXIS)]

    def clamp(self, i: int, a: float) -> float:
        return min(max(a, self.lo[i]), self.hi[i])

    def actual(self, block, f: float) -> tuple[float, float, float]:
        """Where the axes are: at rest, or fraction ``f`` through ``block``."""
        spu, off, lo, hi = self.spu, self.offset, self.lo, self.hi
        if block is None:
            steps = self.steps
            x, y, z = (steps[0] / spu[0] + off[0], steps[1] / spu[1] + off[1],
                       steps[2] / spu[2] + off[2])
        else:
            s0, s1, miss = block.start, block.target, block.miss
            x = (s0[0] + (s1[0] - s0[0]) * f) / spu[0] + off[0] + miss[0] * f
            y = (s0[1] + (s1[1] - s0[1]) * f) / spu[1] + off[1] + miss[1] * f
            z = (s0[2] + (s1[2] - s0[2]) * f) / spu[2] + off[2] + miss[2] * f
        return (min(max(x, lo[0]), hi[0]), min(max(y, lo[1]), hi[1]), min(max(z, lo[2]), hi[2]))

    def encoder(self, x: float) -> float:
        """The X encoder reading for actual X (quantised to ``encoder_resolution_mm``)."""
        r = self.encoder_resolution_mm
        return lround(x / r) * r if r > 0 else x

    def finish(self, block, f: float) -> None:
        """The block stopped at fraction ``f`` (1.0: completed): counters and offsets follow."""
        for i in range(N_AXIS):
            st = block.start[i] + (block.target[i] - block.start[i]) * f
            steps = block.target[i] if f >= 1.0 else lround(st)
            actual = self.clamp(i, st / self.spu[i] + self.offset[i] + block.miss[i] * f)
            self.steps[i] = steps
            self.offset[i] = actual - steps / self.spu[i]

    def set_position(self, steps, actual) -> None:
        """The firmware sets its counters (homing, power-up) while the axes are at ``actual``."""
        for i in range(N_AXIS):
            self.steps[i] = int(steps[i])
            self.offset[i] = actual[i] - self.steps[i] / self.spu[i]

    def draw_faults(self, start, target) -> tuple[tuple[float, float, float], float | None]:
        """The physical faults of a new block (drawn in this order: missed steps, spurious limit)."""
        miss = [0.0, 0.0, 0.0]
        dx = (target[0] - start[0]) / self.spu[0]
        if dx != 0.0 and self.rng.random() < self.missed_steps:
            miss[0] = -math.copysign(min(self.missed_steps_mm, abs(dx)), dx)
        spurious = None
        if self.rng.random() < self.limit_hit:
            spurious = float(self.rng.random())
        return tuple(miss), spurious

    def limit_trigger_f(self, block) -> float | None:
        """Fraction of ``block`` where a limit switch closes (or a spurious trigger), or None."""
        best = block.spurious_f
        for i in range(N_AXIS):
            slope = (block.target[i] - block.start[i]) / self.spu[i] + block.miss[i]
            a0 = block.start[i] / self.spu[i] + self.offset[i]
            if slope > 0.0:
                f = (self.hi[i] - a0) / slope
            elif slope < 0.0:
                f = (self.lo[i] - a0) / slope
            else:
                continue
            if 0.0 <= f < 1.0 and (best is None or f < best):
                best = f
        return best

    def pressed(self, actual) -> str:
        """The limit pins that read triggered (``Pn:``), in XYZ order."""
        eps = 1e-9
        return "".join("XYZ"[i] for i in range(N_AXIS)
                       if actual[i] >= self.hi[i] - eps or actual[i] <= self.lo[i] + eps)
