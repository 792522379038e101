"""analysis.claims: each claim on a constructed case where it holds and one where it fails."""

import numpy as np
import pandas as pd
import pytest

from analysis import claims as C


def positions(x, mean, sd=0.5, mean_abs=None, count=100, col="range_cm"):
    x = np.asarray(x, dtype=float)
    mean = np.broadcast_to(np.asarray(mean, dtype=float), x.shape)
    ma = np.abs(mean) if mean_abs is None else np.broadcast_to(mean_abs, x.shape)
    df = pd.DataFrame({"range_cm": 15.0, "theta_deg": 0.0, "phi_deg": 0.0, "mean": mean,
                       "sd": sd, "mean_abs": ma, "count": count})
    df[col] = x
    return df


R = np.arange(4.6, 19.9, 0.8)
CIRCLE = np.arange(-175.0, 180.1, 5.0)


def test_c1_range_within_diameter():
    ok = C.range_within_diameter(positions(R, 1.0, mean_abs=np.full(R.size, 2.0)))
    assert ok.holds and ok.decided and ok.value == pytest.approx(2.0) and ok.figure == "Fig. 5"
    ma = np.full(R.size, 1.0)
    ma[3] = 5.0
    bad = C.range_within_diameter(positions(R, 1.0, mean_abs=ma))
    assert not bad.holds and bad.value == pytest.approx(5.0)
    # beyond 4.5 diameters does not count
    far = C.range_within_diameter(positions(np.r_[R, 25.0], 1.0,
                                            mean_abs=np.r_[np.full(R.size, 1.0), 9.0]))
    assert far.holds
    assert not C.range_within_diameter(positions([30.0], 1.0)).decided


def test_c2_range_constant_close():
    mean = np.where(R <= 12, 2.0 + 0.02 * R, -1.0 * R)    # flat close in, anything far out
    ok = C.range_constant_close(positions(R, mean))
    assert ok.holds and ok.value < 1.1
    bad = C.range_constant_close(positions(R, 0.5 * R))  # grows 0.5 cm per cm
    assert not bad.holds and bad.value == pytest.approx(0.5 * (R[R <= 12].max() - R.min()))
    und = C.range_constant_close(positions([5.0, 18.0], 1.0))
    assert not und.decided and not und.holds


def test_c3_bearing_biased_negative():
    rng = np.random.default_rng(1)
    ok = C.bearing_biased_negative(positions(CIRCLE, -1.0 + 0.5 * rng.standard_normal(CIRCLE.size),
                                             col="theta_deg"))
    assert ok.holds and ok.value < 0
    bad = C.bearing_biased_negative(positions(CIRCLE, 3.0 * np.sin(np.deg2rad(6 * CIRCLE)),
                                              col="theta_deg"))
    assert not bad.holds                                   # symmetric about zero
    pos = C.bearing_biased_negative(positions(CIRCLE, 0.8, col="theta_deg"))
    assert not pos.holds and pos.value > 0


def test_c4_heading_larger_than_bearing():
    h = positions(CIRCLE, 0.0, sd=1.0, mean_abs=np.full(CIRCLE.size, 4.0), col="phi_deg")
    b = positions(CIRCLE, 0.0, sd=0.5, mean_abs=np.full(CIRCLE.size, 2.0), col="theta_deg")
    ok = C.heading_larger_than_bearing(h, b)
    assert ok.holds and ok.value == pytest.approx(2.0)
    assert "ratio 2.00" in ok.detail and "1.00 vs 0.50 deg" in ok.detail
    bad = C.heading_larger_than_bearing(b, h)
    assert not bad.holds and bad.value == pytest.approx(0.5)
    assert not C.heading_larger_than_bearing(h.iloc[:0], b).decided


def test_c4_is_decided_on_both_the_mean_error_and_the_error_bars():
    # larger mean |error| but smaller error bars: the paper's words fit neither reading alone
    h = positions(CIRCLE, 0.0, sd=0.4, mean_abs=np.full(CIRCLE.size, 4.0), col="phi_deg")
    b = positions(CIRCLE, 0.0, sd=0.8, mean_abs=np.full(CIRCLE.size, 2.0), col="theta_deg")
    claim = C.heading_larger_than_bearing(h, b)
    assert not claim.holds and claim.value == pytest.approx(2.0)
    assert "ratio 0.50" in claim.detail


def test_c5_heading_periodicity():
    rng = np.random.default_rng(2)
    six = 4.0 * np.cos(np.deg2rad(6 * CIRCLE) + 0.3) + 0.5 * rng.standard_normal(CIRCLE.size)
    ok = C.heading_periodicity(positions(CIRCLE, six, col="phi_deg"), n=6)
    assert ok.holds and ok.value > 0.8 and "strongest harmonic 6" in ok.detail
    two = 4.0 * np.cos(np.deg2rad(2 * CIRCLE)) + 0.5 * rng.standard_normal(CIRCLE.size)
    bad = C.heading_periodicity(positions(CIRCLE, two, col="phi_deg"), n=6)
    assert not bad.holds and bad.value < 0.2
    noise = rng.standard_normal(CIRCLE.size)
    assert not C.heading_periodicity(positions(CIRCLE, noise, col="phi_deg"), n=6).holds
    few = C.heading_periodicity(positions(CIRCLE[::8], six[::8], col="phi_deg"), n=6)
    assert not few.decided and "need 13" in few.detail
    # the same test generalises to other platforms
    eight = 3.0 * np.sin(np.deg2rad(8 * CIRCLE))
    assert C.heading_periodicity(positions(CIRCLE, eight, col="phi_deg"), n=8).holds


def test_harmonic_power_recovers_amplitude():
    power, var = C.harmonic_power(CIRCLE, 2.0 * np.cos(np.deg2rad(6 * CIRCLE)), 12)
    assert np.sqrt(2 * power[5]) == pytest.approx(2.0, rel=1e-9)
    assert var == pytest.approx(2.0, rel=1e-9)


def test_claim_to_dict_is_json_ready():
    c = C.range_constant_close(positions([5.0], 1.0))
    d = c.to_dict()
    assert d["value"] is None and d["holds"] is False and d["decided"] is False
