"""use_rnb_data as cu-droplet 264557f computes it: one test per branch.

Expected values are worked out from the source by hand (the reasoning is in each test):
the firmware's basis table {0.866025, -0.5}, {0, -1}, ... with exact zeros, uint8 totals,
float32 arithmetic, its own amplitude constants, and BASELINE_NOISE_THRESHOLD = 7.
"""

import math

import numpy as np
import pytest

from droplet_firmware import range_algorithms as ra
from droplet_firmware.range_algorithms import PI, SHIPPED, Undefined
from tests.conftest import brightness_bytes

F = np.float32


def test_contact_range_all_255_gives_bearing_0_heading_minus_180():
    # 6 x 255 = 1530 wraps to 250 in every total; 250 (0.866025 + 0 - 0.866025 - 0.866025 + 0
    # + 0.866025) cancels exactly, as do the y terms: atan2f(0, 0) = 0; heading pretty(pi) = -pi
    r = ra.run(np.full((6, 6), 255, np.uint8), 255)
    assert float(r.bearing) == 0.0 and float(r.heading) == float(-PI)
    assert float(ra.to_degrees(r.heading)) == -180.0
    assert float(r.range_cm) == pytest.approx(10.0914, abs=1e-4)


def test_uint8_totals_wrap_and_pick_the_best_sensor_after_wrapping():
    # sensor 0: 200 + 100 = 300 -> 44; sensor 1: 50. The best sensor is 1, not 0.
    B = brightness_bytes(e0s0=200, e1s0=100, e2s1=50)
    r = ra.run(B, 255)
    assert int(r.best_s) == 1 and int(r.best_e) == 0       # emitter totals 200, 100, 50
    x = F(F(0.866025) * F(44)) + F(0) * F(50)
    y = F(F(-0.5) * F(44)) + F(-1) * F(50)
    assert float(r.bearing) == float(np.arctan2(y, x))
    # the refinement still takes the largest entry: e0 s0
    assert (int(r.max_e), int(r.max_s)) == (0, 0)


def test_a_total_of_256_is_zero_and_no_positive_total_is_undefined():
    B = brightness_bytes(e2s0=128, e2s1=128)              # emitter 2's total wraps to 0, the only emitter
    r = ra.run(B, 255)
    assert int(r.undefined) == Undefined.UNINITIALISED and np.isnan(r.range_cm)


def test_all_zero_is_no_signal_and_undefined_in_the_firmware():
    r = ra.run(np.zeros((6, 6), np.uint8), 255)
    assert int(r.undefined) == Undefined.UNINITIALISED
    assert float(r.bearing) == 0.0 and float(r.heading) == float(-PI)


@pytest.mark.parametrize("v,zero", [(1, True), (7, True), (8, False), (9, False)])
def test_a_lone_entry_at_or_below_7_gives_range_0(v, zero):
    r = ra.run(brightness_bytes(e0s3=v), 255)
    assert int(r.undefined) == Undefined.DEFINED
    assert (float(r.range_cm) == 0.0) == zero
    assert np.isfinite(r.range_cm) and float(r.range_cm) >= 0


def test_opposite_totals_cancel_exactly():
    # sensors 1 and 4 are {0, -1} and {0, 1}: equal totals give x = 0, y = 0 exactly
    r = ra.run(brightness_bytes(e0s1=90, e3s4=90), 255)
    assert float(r.bearing) == 0.0
    # and the emitters 0 and 3 ({0.866025, -0.5}, {-0.866025, 0.5}) as well: heading -pi
    assert float(r.heading) == float(-PI)


def test_unknown_power_inverts_to_zero_and_the_range_is_the_sensor_offset():
    # inverse_amplitude_model returns 0 at power 100: initial guess 0 + 4; for e0 s3 the range
    # is |2 (basis[3] - basis[0])| = 2 |(-1.73205, 1)| = 3.99999...
    r = ra.run(brightness_bytes(e0s3=50), 100)
    assert float(r.initial_cm) == 4.0
    d = (F(-0.866025) - F(0.866025), F(0.5) - F(-0.5))
    assert float(r.range_cm) == pytest.approx(2 * math.hypot(*map(float, d)), rel=1e-6)
    assert int(r.inverse_calls) == 2


def test_the_firmware_amplitude_constants_at_both_powers():
    # 118 / sqrt(99 + 1) + 3 = 14.8; 33.166 / sqrt(37.5 - 12.5) + 4 = 10.6332
    assert float(SHIPPED.inverse(99.0, 255)) == float(F(F(118) / F(10)) + F(3))
    assert float(SHIPPED.inverse(37.5, 250)) == float(F(F(33.166) / F(5)) + F(4))
    assert np.isnan(SHIPPED.inverse(12.0, 250))      # sqrtf of a negative number
    assert float(SHIPPED.amplitude(13.0, 255)) == 139.0   # 14000 / 100 - 1
    assert float(SHIPPED.amplitude(14.0, 250)) == 23.5    # 1100 / 100 + 12.5


def test_integer_abs_branch_is_below_one_radian_whatever_the_written_breakpoint():
    a = np.array([0.7, 0.99, -0.99, 1.0, 1.5], F)
    s = SHIPPED.sensor(a)
    assert s[1] == F(1) - F(F(F(F(0.99) * F(0.99)) * F(0.99)) * F(0.99))   # inner past 0.618614
    assert s[3] == F(0.125) and s[2] == s[1]
    e = SHIPPED.emitter(np.array([0.9, 1.0], F))
    assert e[1] == F(0.25) and e[0] == (F(0.9375) + F(0.5) * F(F(0.9) * F(0.9))) - F(
        F(F(0.9) * F(0.9)) * F(F(0.9) * F(0.9)))


def test_power_250_weak_matrix_reaches_abs_with_nan_and_is_flagged():
    # a lone e0 s0 = 10: bearing -30 deg, heading -180, alpha and beta ~0, so S E ~ 0.9375 and
    # 10 / S E = 10.67 < 12.5: sqrtf(negative) makes the initial range NaN; the entry (above
    # 7) then takes the integer abs() of a NaN angle (undefined in C)
    B = brightness_bytes(e0s0=10)
    r = ra.run(B, 250)
    assert np.isnan(r.initial_cm) and int(r.undefined) == Undefined.NAN_ABS


def test_power_250_nan_range_keeps_the_angles():
    # a defined NaN: the initial guess is finite (best pair e4 s2 = 11 is far off-axis, so
    # 11 / S E > 12.5), the largest entry's own 11 / S E is not, and its sqrtf is NaN
    L_es = np.array([[0, 0, 0, 0, 2, 0], [0, 0, 0, 2, 3, 0], [1, 0, 0, 0, 0, 0],
                     [1, 1, 0, 2, 1, 0], [2, 10, 11, 0, 0, 0], [0, 2, 1, 2, 0, 2]], np.uint8)
    r = ra.run(L_es, 250)
    assert np.isfinite(r.initial_cm) and int(r.undefined) == Undefined.DEFINED and np.isnan(r.range_cm)


def test_batches_and_mixed_powers_equal_one_matrix_at_a_time():
    rng = np.random.default_rng(5)
    B = rng.integers(0, 256, (40, 6, 6)).astype(np.uint8)
    P = rng.choice([250, 255], 40)
    whole = ra.run(B, P)
    for k in range(40):
        one = ra.run(B[k], int(P[k]))
        for name in ("range_cm", "bearing", "heading", "undefined"):
            a, b = getattr(whole, name)[k], getattr(one, name)
            assert (a == b) or (np.isnan(a) and np.isnan(b))
