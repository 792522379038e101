"""analysis.platform.wrap_angle: the one angle wrap, radians by default, degrees on request."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from analysis.platform import wrap_angle
from rig.kinematics import wrap_deg, wrap_rad


def test_the_interval_is_half_open_at_minus_a_half_turn():
    assert float(wrap_angle(-math.pi)) == math.pi
    assert float(wrap_angle(math.pi)) == math.pi
    assert float(wrap_angle(3 * math.pi)) == math.pi
    np.testing.assert_array_equal(wrap_angle([-180.0, 180.0, 540.0, -540.0, 190.0, -190.0, 0.0],
                                             half_turn=180.0),
                                  [180.0, 180.0, 180.0, 180.0, -170.0, 170.0, 0.0])
    assert wrap_angle(np.zeros((2, 3))).shape == (2, 3)


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrapped_angles_differ_by_whole_turns_and_lie_in_the_interval(a):
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi
    turns = (a - w) / (2 * math.pi)
    assert abs(turns - round(turns)) < 1e-9 * max(1.0, abs(a))
    d = float(wrap_angle(a, half_turn=180.0))
    assert -180.0 < d <= 180.0
    assert abs((a - d) / 360.0 - round((a - d) / 360.0)) < 1e-9 * max(1.0, abs(a))


@given(st.floats(-1e6, 1e6, allow_nan=False), st.sampled_from([math.pi, 180.0]))
def test_a_single_number_wraps_bit_for_bit_as_an_array_does(a, half_turn):
    one = wrap_angle(a, half_turn=half_turn)
    assert isinstance(one, float)
    assert one == float(wrap_angle(np.array([a]), half_turn=half_turn)[0])
    as_numpy = wrap_angle(np.float64(a), half_turn=half_turn)    # numpy in, numpy out
    assert isinstance(as_numpy, np.ndarray) and float(as_numpy) == one


def test_whole_degrees_wrap_exactly():
    deg = np.arange(-1080.0, 1081.0, 0.9 * 10)
    w = wrap_angle(deg, half_turn=180.0)
    assert np.all(w == np.round(w))          # whole degrees stay whole (no trip through radians)


def test_the_rig_wraps_with_it_and_returns_floats():
    assert wrap_deg(-180.0) == 180.0 and isinstance(wrap_deg(10.0), float)
    assert wrap_rad(-math.pi) == math.pi and isinstance(wrap_rad(0.5), float)
    assert wrap_deg(370.0) == 10.0 and wrap_deg(-190.0) == 170.0


@given(st.lists(st.floats(-20.0, 20.0, allow_nan=False), min_size=1, max_size=40),
       st.sampled_from([math.pi, 180.0]))
def test_an_array_wraps_as_the_remainder_does_whether_or_not_it_is_inside_already(a, half_turn):
    # the array path takes the remainder only of the angles outside: the result must be the
    # remainder's formula bit for bit (sign of zero included) on any mix
    a = np.asarray(a) * (half_turn / math.pi)
    ref = np.mod(a + half_turn, 2 * half_turn) - half_turn
    ref = np.where(ref == -half_turn, half_turn, ref)
    got = wrap_angle(a, half_turn=half_turn)
    assert np.array_equal(got, ref) and np.array_equal(np.signbit(got), np.signbit(ref))
