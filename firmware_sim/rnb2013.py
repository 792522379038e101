"""The 2013 Droplet firmware's range/bearing/heading estimate, slips included.

A copy of what Range_Algorithms.c (cu-droplet, 2013) computes from the
brightness matrix, so the emulator prints what the real firmware would:

- row totals (sensor_total) and column totals (emitter_total) summed in
  uint8, so they wrap at close range;
- bearing = atan2 of the sensor-total-weighted basis sum;
- heading = pretty_angle(bearing + pi - atan2(emitter-total-weighted basis sum));
- best sensor / best emitter = first argmax of the (wrapped) totals;
  far-field alpha, beta for that pair; R0 = A^-1(b / (S E)) + 2 rho;
- refinement for the pair with the largest entry (first in [emitter][sensor]
  order; 0 if that entry is not above 7): TX's emitter placed at
  R0 (cos bearing, sin bearing) + rho * basis[e], *not* rotated by the heading;
  alpha, beta from there, r = A^-1(b / (S E)), and
  R = |r (cos alpha, sin alpha) + rho (basis[s] - basis[e])| -- alpha here is
  relative to the sensor, so r is not rotated into RX's frame (a fourth slip
  of the original code);
- the models use integer abs(): the polynomial branch holds for |angle| < 1 rad;
- the amplitude model is the firmware's own: power 255: 118 / sqrt(x + 1) + 3,
  power 250: 33.166 / sqrt(x - 12.5) + 4, any other power: 0 (the firmware
  prints an "Unexpected power" line at each call: `Trace.inverse_calls` counts them).

`trace` also returns what the firmware's diagnostics test: the far-field alpha and
beta of the best sensor/emitter (printed when outside [-pi/2, pi/2]) and EC.

Computed in float64 (the AVR uses float32: last printed digits may differ).
Matrices here are M[i, j] (row i = RX sensor, column j = TX emitter).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["pretty_angle", "sensor_model_2013", "emitter_model_2013",
           "inverse_amplitude_2013", "estimate", "trace", "Trace"]

BASELINE_NOISE_THRESHOLD = 7


def pretty_angle(a: float) -> float:
    """Wrap an angle (rad) to [-pi, pi) the way the firmware's fmodf code does."""
    if a >= 0:
        return math.fmod(a + math.pi, 2 * math.pi) - math.pi
    return math.fmod(a - math.pi, 2 * math.pi) + math.pi


def _int_abs(x: float) -> int:
    """C's abs() applied to a float: truncated toward zero first."""
    return abs(int(x)) if math.isfinite(x) else 1 << 30


def sensor_model_2013(alpha: float) -> float:
    """The firmware's S(alpha) with its integer-abs branch test."""
    a4 = alpha ** 4
    if _int_abs(alpha) < 0.618614:
        return 1 - a4
    return 1 / (8 * a4)


def emitter_model_2013(beta: float) -> float:
    """The firmware's E(beta) with its integer-abs branch test."""
    b2 = beta * beta
    if _int_abs(beta) < 0.720527:
        return 0.9375 + 0.5 * b2 - b2 * b2
    return 1 / (4 * b2 * b2)


def inverse_amplitude_2013(x: float, power: int) -> float:
    """The firmware's A^-1 (cm) for the power bytes it knows; nan where sqrt fails."""
    if power == 255:
        v = x + 1
        return 118 / math.sqrt(v) + 3 if v > 0 else (math.inf if v == 0 else math.nan)
    if power == 250:
        v = x - 12.5
        return 33.166 / math.sqrt(v) + 4 if v > 0 else (math.inf if v == 0 else math.nan)
    return 0.0


@dataclass(frozen=True)
class Trace:
    """One run of use_rnb_data: the estimate and what its diagnostics look at.

    range_cm, bearing, heading (rad); alpha, beta (rad): get_initial_range_guess's
    far-field angles for best_s / best_e; ec: S(alpha) E(beta); inverse_calls: calls
    of inverse_amplitude_model (1 + entries above BASELINE_NOISE_THRESHOLD).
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


def estimate(m: np.ndarray, power: int, angles_rad, rho_cm: float) -> tuple[float, float, float]:
    """(range cm, bearing rad, heading rad) as the 2013 firmware computes them.

    m: measured matrix M[i, j] (RX sensor i, TX emitter j), counts 0-255.
    angles_rad: the firmware's basis angles; rho_cm: its sensor radius.
    """
    t = trace(m, power, angles_rad, rho_cm)
    return t.range_cm, t.bearing, t.heading


def trace(m: np.ndarray, power: int, angles_rad, rho_cm: float) -> Trace:
    """`estimate` with the intermediate values the firmware's diagnostics test."""
    b = np.asarray(m, dtype=np.int64).tolist()   # b[s][e], Python ints (scalar loops below)
    n = len(b)
    psi = [float(a) for a in angles_rad]
    bx = [math.cos(a) for a in psi]
    by = [math.sin(a) for a in psi]
    sensor_total = [sum(row) & 0xFF for row in b]
    emitter_total = [sum(col) & 0xFF for col in zip(*b)]

    bearing = math.atan2(sum(by[i] * sensor_total[i] for i in range(n)),
                         sum(bx[i] * sensor_total[i] for i in range(n)))
    tx_bearing = math.atan2(sum(by[j] * emitter_total[j] for j in range(n)),
                            sum(bx[j] * emitter_total[j] for j in range(n)))
    heading = pretty_angle(bearing + math.pi - tx_bearing)

    # initial range guess (far field) from the best sensor / best emitter
    best_s = best_e = 0
    big_s = big_e = 0
    for k in range(n):
        if emitter_total[k] > big_e:
            best_e, big_e = k, emitter_total[k]
        if sensor_total[k] > big_s:
            best_s, big_s = k, sensor_total[k]
    alpha = pretty_angle(bearing - psi[best_s])
    beta = pretty_angle(bearing - heading - psi[best_e] - math.pi)
    ec = sensor_model_2013(alpha) * emitter_model_2013(beta)
    alpha0, beta0 = alpha, beta
    amplitude = b[best_s][best_e] / ec if ec > 0 else 0.0
    r0 = inverse_amplitude_2013(amplitude, power) + 2 * rho_cm

    # refinement at the pair with the largest entry, first in [emitter][sensor] order
    max_b, max_e, max_s = 0, 0, 0
    calls = 1
    for e in range(n):
        for s in range(n):
            if b[s][e] > max_b:
                max_b, max_e, max_s = b[s][e], e, s
            calls += b[s][e] > BASELINE_NOISE_THRESHOLD

    def done(r: float) -> Trace:
        return Trace(r, bearing, heading, alpha0, beta0, best_s, best_e, ec, calls)

    if max_b <= BASELINE_NOISE_THRESHOLD:
        return done(0.0)
    e, s = max_e, max_s
    rx_x, rx_y = rho_cm * bx[s], rho_cm * by[s]
    tx_x = rho_cm * bx[e] + r0 * math.cos(bearing)
    tx_y = rho_cm * by[e] + r0 * math.sin(bearing)
    alpha = pretty_angle(math.atan2(tx_y - rx_y, tx_x - rx_x) - psi[s])
    beta = pretty_angle(math.atan2(rx_y - tx_y, rx_x - tx_x) - psi[e] - heading)
    se = sensor_model_2013(alpha) * emitter_model_2013(beta)
    rij = inverse_amplitude_2013(max_b / se, power)
    cx = rij * math.cos(alpha) + rho_cm * (bx[s] - bx[e])
    cy = rij * math.sin(alpha) + rho_cm * (by[s] - by[e])
    return done(math.sqrt(cx * cx + cy * cy))
