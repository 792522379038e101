"""The 2013 Droplet firmware's range/bearing/heading estimate, as the emulator prints it.

The computation is `droplet_firmware.range_algorithms` (the one implementation of
cu-droplet 264557f's Range_Algorithms.c, in the AVR's single precision), which the host's
``--method firmware-2013`` runs too: the emulated firmware prints exactly what the host
computes from the printed matrix. This module adapts it to the console's scalar use: `trace` also returns
what the firmware's diagnostics test (the far-field alpha and beta of the best sensor /
emitter, printed when outside [-pi/2, pi/2], EC, and the calls of inverse_amplitude_model,
each of which prints "Unexpected power" at a power byte other than 250 and 255).

Matrices here are M[i, j] (row i = RX sensor, column j = TX emitter). Where the firmware's
result is undefined in C (no positive total: indices read uninitialised; a NaN angle into
the integer abs()), the range is NaN and the angles are the firmware's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from droplet_firmware import range_algorithms as fw
from droplet_firmware.range_algorithms import SHIPPED

__all__ = ["pretty_angle", "sensor_model_2013", "emitter_model_2013",
           "inverse_amplitude_2013", "to_degrees", "estimate", "trace", "Trace"]

BASELINE_NOISE_THRESHOLD = fw.BASELINE_NOISE_THRESHOLD


def pretty_angle(a: float) -> float:
    """The firmware's wrap to [-pi, pi) (float32 fmodf code)."""
    return float(fw.pretty_angle(a))


def to_degrees(rad: float) -> float:
    """main.c's ``x*180/M_PI`` in float32 (no wrapping)."""
    return float(fw.to_degrees(rad))


def sensor_model_2013(alpha: float) -> float:
    """The firmware's S(alpha) with its integer-abs branch test."""
    return float(SHIPPED.sensor(alpha))


def emitter_model_2013(beta: float) -> float:
    """The firmware's E(beta) with its integer-abs branch test."""
    return float(SHIPPED.emitter(beta))


def inverse_amplitude_2013(x: float, power: int) -> float:
    """The firmware's A^-1 (cm): 250 and 255 its own constants, 0 at any other power."""
    return float(SHIPPED.inverse(x, power))


@dataclass(frozen=True)
class Trace:
    """One run of use_rnb_data: the estimate and what its diagnostics look at.

    range_cm, bearing, heading (rad); alpha, beta (rad): get_initial_range_guess's
    far-field angles for best_s / best_e; ec: S(alpha) E(beta); inverse_calls: calls
    of inverse_amplitude_model (1 + entries above BASELINE_NOISE_THRESHOLD); undefined:
    the Flag code of a case C leaves undefined (0 when defined).
    """

    range_cm: float
    bearing: float
    heading: float
    alpha: float
    beta: float
    best_s: int
    best_e: int
    ec: float
    inverse_calls: int
    undefined: int = 0


def estimate(m: np.ndarray, power: int) -> tuple[float, float, float]:
    """(range cm, bearing rad, heading rad) as the 2013 firmware computes them.

    m: measured matrix M[i, j] (RX sensor i, TX emitter j), counts 0-255."""
    t = trace(m, power)
    return t.range_cm, t.bearing, t.heading


def trace(m: np.ndarray, power: int) -> Trace:
    """`estimate` with the intermediate values the firmware's diagnostics test.

    The firmware knows six directions only: another world's matrix gets no estimate (NaN)."""
    m = np.asarray(m)
    if m.shape != (fw.N, fw.N):
        nan = float("nan")
        return Trace(nan, nan, nan, nan, nan, 0, 0, nan,
                     1 + int((m > BASELINE_NOISE_THRESHOLD).sum()))
    r = fw.run(fw.matrix_bytes(m), int(power))
    best_s = max(int(r.best_s), 0)      # an undefined index prints as the first one
    best_e = max(int(r.best_e), 0)
    return Trace(float(r.range_cm), float(r.bearing), float(r.heading), float(r.alpha0),
                 float(r.beta0), best_s, best_e, float(r.ec), int(r.inverse_calls),
                 int(r.undefined))
