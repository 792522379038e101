"""firmware-2013 as one of the host's estimators: the firmware's computation
(`droplet_firmware.range_algorithms`, tested branch by branch beside it) behind the
estimators' interface: screening flags, the C source's undefined cases as flags, the
matrices' orientation L[sensor, emitter], and which model functions the robot carries."""

import dataclasses

import numpy as np
import pytest

from analysis.estimators import Flag, firmware2013 as fw
from analysis.models import ModelSet, OffsetInverseSquare
from droplet_firmware import range_algorithms as ra
from droplet_firmware.range_algorithms import Undefined
from tests.conftest import brightness_bytes


@pytest.fixture(scope="module")
def published():
    return ModelSet.published()


def test_the_flags_name_the_firmware_s_undefined_cases():
    assert Flag.UNDEFINED_UNINITIALISED == Undefined.UNINITIALISED
    assert Flag.UNDEFINED_NAN_ABS == Undefined.NAN_ABS
    assert Flag.OK == Undefined.DEFINED


def test_contact_range_estimate_and_its_pair(published):
    est = fw.estimate(np.full((6, 6), 255.0), published)
    assert est.flag[()] == Flag.OK and est.bearing[()] == 0.0
    assert est.range_cm[()] == pytest.approx(10.0914, abs=1e-4)
    assert (est.pair_sensor[()], est.pair_emitter[()]) == (0, 0)   # the first largest entry


def test_estimate_reads_L_sensor_emitter_as_the_transposed_bytes(published):
    B = brightness_bytes(e0s0=200, e1s0=100, e2s1=50)
    L = np.swapaxes(B, 0, 1).astype(float)
    est = fw.estimate(L, published)
    r = ra.run(B, 255)
    assert est.bearing[()] == float(r.bearing) and est.heading[()] == float(r.heading)
    assert est.range_cm[()] == float(r.range_cm)
    assert (est.pair_sensor[()], est.pair_emitter[()]) == (0, 0)


def test_no_positive_total_is_flagged_undefined_with_the_angles_kept(published):
    B = brightness_bytes(e2s0=128, e2s1=128)              # emitter 2's total wraps to 0, the only emitter
    est = fw.estimate(np.swapaxes(B, 0, 1).astype(float), published)
    assert est.flag[()] == Flag.UNDEFINED_UNINITIALISED
    assert np.isnan(est.range_cm[()]) and np.isfinite(est.bearing[()])  # angles are defined
    assert est.flag_names[()] == "undefined_uninitialised"


def test_all_zero_is_no_signal(published):
    assert fw.estimate(np.zeros((6, 6)), published).flag[()] == Flag.NO_SIGNAL


def test_zero_range_is_a_result_not_a_flag(published):
    L = np.zeros((6, 6))
    L[3, 0] = 7.0                              # sensor 3, emitter 0
    est = fw.estimate(L, published)
    assert est.flag[()] == Flag.OK and est.range_cm[()] == 0.0


def test_power_250_nan_abs_is_flagged_and_keeps_the_heading(published):
    B = brightness_bytes(e0s0=10)
    est = fw.estimate(np.swapaxes(B, 0, 1).astype(float), published, power=250)
    assert est.flag[()] == Flag.UNDEFINED_NAN_ABS and np.isfinite(est.heading[()])


def test_power_250_nan_range_is_out_of_model_and_keeps_the_angles(published):
    L_es = np.array([[0, 0, 0, 0, 2, 0], [0, 0, 0, 2, 3, 0], [1, 0, 0, 0, 0, 0],
                     [1, 1, 0, 2, 1, 0], [2, 10, 11, 0, 0, 0], [0, 2, 1, 2, 0, 2]], np.uint8)
    r = ra.run(L_es, 250)
    est = fw.estimate(np.swapaxes(L_es, 0, 1).astype(float), published, power=250)
    assert est.flag[()] == Flag.OUT_OF_MODEL and np.isnan(est.range_cm[()])
    assert est.bearing[()] == float(r.bearing) and est.heading[()] == float(r.heading)


def test_the_aligned_far_pose_estimates_its_range(published):
    # a sensor-0 / emitter-3 line-up at 20 cm from the published forward model
    from analysis.forward import brightness
    p = published.platform
    L = np.round(brightness(published, 20.0, p.angles[0], p.angles[0] + np.pi - p.angles[3]))
    est = fw.estimate(L, published)
    assert est.flag[()] == Flag.OK and est.range_cm[()] == pytest.approx(20.0, abs=1.5)
    assert abs(np.degrees(est.bearing[()]) + 30) < 1.0


def test_models_mode_uses_the_exported_functions_not_the_shipped_ones(published):
    # the published models in "models" mode: 118.32 and the 0.6186 breakpoint on fabsf
    L = np.full((6, 6), 255.0)
    shipped = fw.estimate(L, published)
    models = fw.estimate(L, published, functions="models")
    assert models.range_cm[()] != shipped.range_cm[()]
    assert models.bearing[()] == shipped.bearing[()]
    other = dataclasses.replace(published, amplitude_models={
        255: OffsetInverseSquare(a=12000.0, r0=2.5, c=0.0)})
    assert fw.functions_for(other).name == "models"
    assert fw.functions_for(published).name == "shipped"
