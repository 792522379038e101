"""``Range_Algorithms.c`` of cu-droplet 264557f: ``use_rnb_data`` and what it calls, slips included.

Written from reading that source, in the arithmetic the AVR performs:
- every ``float`` of the source is np.float32 and every operation is rounded to single
  precision in the source's order (avr-gcc's double is 32-bit, so the double constants,
  M_PI among them, are floats too); the basis table is the firmware's own, with its
  6-digit constants and exact zeros, so balanced totals give atan2f(0, 0) = 0;
- row and column totals are ``uint8_t`` and wrap past 255;
- bearing = atan2f of the total-weighted basis sum; heading = pretty_angle(bearing + pi -
  the emitter totals' atan2f); both are kept whatever becomes of the range;
- the initial range uses the best sensor and best emitter chosen separately from the totals
  (first strict maximum) and the model functions the firmware calls;
- the refinement takes the first largest entry in [emitter][sensor] order: 0 cm when that
  entry is not above BASELINE_NOISE_THRESHOLD, else the entry's own range, with TX's emitter
  placed at the initial range along the bearing (not rotated by the heading) and R rebuilt
  from r along the *relative* angle alpha.

The shipped model functions (`SHIPPED`): the branch test is the integer ``abs()`` of
stdlib.h applied to a float (truncated toward zero, so the polynomial branch holds for every
|angle| < 1 rad whatever the 0.618614 / 0.720527 written there), and the firmware's own
amplitude constants (118 / sqrtf(x + 1) + 3 at power 255, 33.166 / sqrtf(x - 12.5) + 4 at
power 250, 0 at any other power). Every function takes and returns np.float32 arrays;
``integer_abs`` says whether a NaN angle reaches C's ``abs()``.

Where the C standard gives the source no meaning, the result says so (`Undefined`) rather
than guess: UNINITIALISED when every sensor or every emitter total is zero (best_s / best_e
are then read before any assignment; also maxE / maxS when no entry is positive), or when
S E is not positive (``amplitude`` is then never assigned); NAN_ABS when a NaN angle reaches
the integer ``abs()`` of the shipped models (NaN converted to int). Their range is NaN, their
bearing and heading (well defined) are kept.

Matrices are brightness_matrix[emitter][sensor] bytes, as the firmware stores them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

F = np.float32

#: M_PI as avr-gcc has it (its double is 32-bit): every M_PI expression is float arithmetic.
PI = F(np.pi)


def f32(x) -> np.ndarray:
    """x as np.float32 (the AVR's float and double)."""
    return np.asarray(x, dtype=F)


# --- the shipped functions ----------------------------------------------------------------

def _int_abs_is_zero(x: np.ndarray) -> np.ndarray:
    """abs((int)x) < t for the firmware's thresholds t in (0, 1]: true exactly when |x| < 1
    (finite x; NaN is the caller's undefined case)."""
    with np.errstate(invalid="ignore"):
        return np.abs(x) < F(1)


class Shipped2013:
    """The 264557f definitions of the four functions."""

    integer_abs = True
    powers = (250, 255)
    name = "shipped"

    @staticmethod
    def sensor(alpha) -> np.ndarray:
        a = f32(alpha)
        a4 = a * a * a * a                     # ((a a) a) a, each rounded
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return np.where(_int_abs_is_zero(a), F(1) - a4, F(1) / (F(8) * a4))

    @staticmethod
    def emitter(beta) -> np.ndarray:
        b = f32(beta)
        b2 = b * b
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inner = (F(0.9375) + F(0.5) * b2) - b2 * b2
            outer = F(1) / ((F(4) * b2) * b2)
        return np.where(_int_abs_is_zero(b), inner, outer)

    @staticmethod
    def inverse(x, power: int) -> np.ndarray:
        x = f32(x)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if power == 255:
                return F(118) / np.sqrt(x + F(1)) + F(3)
            if power == 250:
                return F(33.166) / np.sqrt(x - F(12.5)) + F(4)
        return np.zeros_like(x)               # the firmware prints "Unexpected power" and returns 0

    @staticmethod
    def amplitude(r, power: int) -> np.ndarray:
        r = f32(r)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if power == 255:
                return F(14000) / ((r - F(3)) * (r - F(3))) - F(1)
            if power == 250:
                return F(1100) / ((r - F(4)) * (r - F(4))) + F(12.5)
        return np.zeros_like(r)


SHIPPED = Shipped2013()


# --- use_rnb_data -------------------------------------------------------------------------

#: Entries at or below this (counts) give range_matrix 0 (Range_Algorithms.h).
BASELINE_NOISE_THRESHOLD = 7
#: DROPLET_RADIUS and DROPLET_SENSOR_RADIUS (cm, integers in the source).
DROPLET_RADIUS = 2
SENSOR_RADIUS = 2
#: The firmware's ``basis`` table (unit vectors of the six directions) and ``basis_angle``.
BASIS = np.array([[0.866025, -0.5], [0.0, -1.0], [-0.866025, -0.5],
                  [-0.866025, 0.5], [0.0, 1.0], [0.866025, 0.5]], dtype=F)
BASIS_ANGLE = np.array([-0.523599, -1.5708, -2.61799, 2.61799, 1.5708, 0.523599], dtype=F)
#: atan2f of each basis row (the initial guess takes the direction's angle this way).
BASIS_ATAN2 = np.arctan2(BASIS[:, 1], BASIS[:, 0]).astype(F)
N = 6


def pretty_angle(a) -> np.ndarray:
    """The firmware's wrap to [-pi, pi): fmodf(a + pi, 2 pi) - pi for a >= 0, else
    fmodf(a - pi, 2 pi) + pi, in float32 (NaN stays NaN)."""
    a = np.asarray(a, dtype=F)
    two_pi = F(2) * PI
    with np.errstate(invalid="ignore"):
        return np.where(a >= 0, np.fmod(a + PI, two_pi) - PI, np.fmod(a - PI, two_pi) + PI)


def to_degrees(rad) -> np.ndarray:
    """main.c's ``x*180/M_PI`` in float32, the degrees a result line prints."""
    return (np.asarray(rad, dtype=F) * F(180)) / PI


class Undefined(IntEnum):
    """Whether the C source defines the result (numbered as the host's estimate flags)."""

    DEFINED = 0
    UNINITIALISED = 8   # best_s/best_e/maxE/maxS or amplitude read uninitialised
    NAN_ABS = 9         # a NaN angle converted to int by the models' integer abs()


def _accumulate(totals: np.ndarray, column: int) -> np.ndarray:
    """x_sum = x_sum + basis[i][column] * total[i], i = 0..5, each step in float32."""
    acc = np.zeros(totals.shape[:-1], dtype=F)
    for i in range(N):
        acc = acc + BASIS[i, column] * totals[..., i]
    return acc


@dataclass
class Result:
    """One run of use_rnb_data per matrix (batch-shaped arrays; float32 unless said).

    range_cm, bearing, heading (rad) as the firmware stores them; initial_cm (range_upper_limit);
    alpha0, beta0, ec: get_initial_range_guess's far-field angles of best_s / best_e and
    S(alpha0) E(beta0); max_s, max_e: the refinement pair (-1 when no entry is positive);
    inverse_calls: calls of inverse_amplitude_model; undefined: Flag code of the undefined
    case (Undefined.DEFINED when defined)."""

    range_cm: np.ndarray
    bearing: np.ndarray
    heading: np.ndarray
    initial_cm: np.ndarray
    alpha0: np.ndarray
    beta0: np.ndarray
    ec: np.ndarray
    best_s: np.ndarray
    best_e: np.ndarray
    max_s: np.ndarray
    max_e: np.ndarray
    inverse_calls: np.ndarray
    undefined: np.ndarray


def run(B_es, power, functions=SHIPPED) -> Result:
    """The firmware's computation on brightness_matrix[emitter][sensor] (uint8, (..., 6, 6)).

    `power`: the power byte, an int or batch-shaped ints; `functions`: the four model functions (`SHIPPED`, or a set with the same attributes)."""
    B = np.asarray(B_es)
    if B.dtype != np.uint8:
        raise ValueError("brightness matrices must be uint8 (the firmware's bytes)")
    if B.shape[-2:] != (N, N):
        raise ValueError(f"the firmware's matrices are 6 x 6, got {B.shape}")
    batch = B.shape[:-2]
    power = np.broadcast_to(np.asarray(power, dtype=int), batch)
    sensor_total = B.sum(axis=-2, dtype=np.uint8)       # fill_S_and_T, uint8_t: wraps
    emitter_total = B.sum(axis=-1, dtype=np.uint8)
    st, et = sensor_total.astype(F), emitter_total.astype(F)

    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        bearing = np.arctan2(_accumulate(st, 1), _accumulate(st, 0)).astype(F)
        tx_bearing = np.arctan2(_accumulate(et, 1), _accumulate(et, 0)).astype(F)
        heading = pretty_angle((bearing + PI) - tx_bearing)

        # get_initial_range_guess
        best_s = sensor_total.argmax(axis=-1)
        best_e = emitter_total.argmax(axis=-1)
        unset = (sensor_total.max(axis=-1, initial=0) == 0) | (emitter_total.max(axis=-1, initial=0) == 0)
        alpha0 = pretty_angle(bearing - BASIS_ATAN2[best_s])
        beta0 = pretty_angle(((bearing - heading) - BASIS_ATAN2[best_e]) - PI)
        ec = (functions.sensor(alpha0) * functions.emitter(beta0)).astype(F)
        unset |= ~(ec > 0)                                   # amplitude never assigned
        lam0 = np.take_along_axis(B.reshape(batch + (N * N,)),
                                  (best_e * N + best_s)[..., None], -1)[..., 0].astype(F)
        amplitude = lam0 / np.where(ec > 0, ec, F(1))
        initial = _by_power(functions.inverse, amplitude, power) + F(2 * DROPLET_RADIUS)

        # range_estimate: every entry above the threshold is computed; the largest one's is used
        bright = B > BASELINE_NOISE_THRESHOLD
        e_idx = np.arange(N)[:, None]
        s_idx = np.arange(N)[None, :]
        R0 = initial[..., None, None]
        rx_x, rx_y = F(SENSOR_RADIUS) * BASIS[s_idx, 0], F(SENSOR_RADIUS) * BASIS[s_idx, 1]
        tx_x = F(SENSOR_RADIUS) * BASIS[e_idx, 0] + R0 * np.cos(bearing)[..., None, None]
        tx_y = F(SENSOR_RADIUS) * BASIS[e_idx, 1] + R0 * np.sin(bearing)[..., None, None]
        alpha = np.arctan2(tx_y - rx_y, tx_x - rx_x).astype(F) - BASIS_ANGLE[s_idx]
        beta = (np.arctan2(rx_y - tx_y, rx_x - tx_x).astype(F) - BASIS_ANGLE[e_idx]) \
            - heading[..., None, None]
        alpha, beta = pretty_angle(alpha), pretty_angle(beta)
        nan_abs = np.zeros(batch, dtype=bool)
        if functions.integer_abs:
            nan_abs = (bright & (np.isnan(alpha) | np.isnan(beta))).any(axis=(-2, -1))
        se = (functions.sensor(alpha) * functions.emitter(beta)).astype(F)
        mag = _by_power(functions.inverse, B.astype(F) / se, power[..., None, None]
                        if power.ndim else power)
        calc_x = mag * np.cos(alpha) + F(SENSOR_RADIUS) * (BASIS[s_idx, 0] - BASIS[e_idx, 0])
        calc_y = mag * np.sin(alpha) + F(SENSOR_RADIUS) * (BASIS[s_idx, 1] - BASIS[e_idx, 1])
        range_matrix = np.where(bright, np.sqrt(calc_x * calc_x + calc_y * calc_y), F(0))

    flat = B.reshape(batch + (N * N,))
    k = flat.argmax(axis=-1)
    positive = flat.max(axis=-1, initial=0) > 0
    unset |= ~positive
    rng = np.take_along_axis(range_matrix.reshape(batch + (N * N,)), k[..., None], -1)[..., 0]
    undefined = np.where(unset, Undefined.UNINITIALISED,
                         np.where(nan_abs, Undefined.NAN_ABS, Undefined.DEFINED)).astype(np.int8)
    rng = np.where(undefined == Undefined.DEFINED, rng, F(np.nan))
    calls = 1 + bright.sum(axis=(-2, -1))
    return Result(rng.astype(F), bearing, heading, initial.astype(F), alpha0, beta0, ec,
                  np.where(unset, -1, best_s), np.where(unset, -1, best_e),
                  np.where(positive, k % N, -1), np.where(positive, k // N, -1), calls, undefined)


def _by_power(func, x: np.ndarray, power) -> np.ndarray:
    """func(x, p) with each matrix's power byte (one call when they share it)."""
    p = np.asarray(power)
    if p.size == 0:
        return np.asarray(func(x, 255), dtype=F)
    if (p == p.flat[0]).all():
        return np.asarray(func(x, int(p.flat[0])), dtype=F)
    out = np.empty(np.broadcast_shapes(x.shape, p.shape), dtype=F)
    pb = np.broadcast_to(p, out.shape)
    xb = np.broadcast_to(x, out.shape)
    for q in np.unique(p):
        sel = pb == q
        out[sel] = func(xb[sel], int(q))
    return out


def matrix_bytes(L) -> np.ndarray:
    """L[sensor, emitter] (counts) as the firmware's brightness_matrix[emitter][sensor] bytes
    (rounded, clipped to 0-255)."""
    L = np.asarray(L, dtype=float)
    with np.errstate(invalid="ignore"):
        B = np.clip(np.round(np.where(np.isfinite(L), L, 0.0)), 0, 255).astype(np.uint8)
    return np.swapaxes(B, -1, -2)


def angles_deg(L) -> tuple[float, float]:
    """(bearing, heading) in degrees as a 264557f result line prints them for L[sensor, emitter]."""
    r = run(matrix_bytes(L), 255)
    return float(to_degrees(r.bearing)), float(to_degrees(r.heading))
