"""The forward model's conventions and symmetries (docs/architecture.md, Conventions)."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from analysis.forward import brightness, pair_geometry, pair_geometry_of
from analysis.platform import Platform, wrap_angle

from tests.conftest import models_on

# R > 7 cm keeps every r_ij beyond the amplitude law's pole r0 = 3 cm (n = 12 faces channels at R - 4)
poses = st.tuples(st.floats(7.5, 40.0), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi))
ns = st.sampled_from([6, 8, 12])


def test_droplet_platform_conventions():
    p = Platform.droplet()
    np.testing.assert_allclose(np.rad2deg(p.angles), [-30, -90, -150, 150, 90, 30])
    assert p.rho_cm == 2.0 and p.body_diameter_cm == 4.4


def test_shape_and_batching(published):
    R = np.full((3, 4), 12.0)
    L = brightness(published, R, 0.1, 0.2)
    assert L.shape == (3, 4, 6, 6)
    np.testing.assert_allclose(L[1, 2], brightness(published, 12.0, 0.1, 0.2))


def test_facing_pair_lights_the_facing_channels(published):
    # TX straight ahead (theta = 0) and facing RX (phi = pi): sensors 0 and 5 (at -30/+30)
    # see emitters 5 and 0 (at -150/+150 in RX's frame) head-on, 30 deg off axis each.
    L = brightness(published, 15.0, 0.0, np.pi)
    i, j = np.unravel_index(np.argmax(L), L.shape)
    assert (i, j) in {(0, 5), (5, 0)}
    assert L[0, 5] == pytest.approx(L[5, 0])
    g = pair_geometry(published.platform, 15.0, 0.0, np.pi)
    assert np.rad2deg(g.alpha[0, 5]) == pytest.approx(30.0)
    assert np.rad2deg(g.beta[0, 5]) == pytest.approx(-30.0)
    assert g.r[0, 5] == pytest.approx(15.0 - 2 * 2.0 * np.cos(np.pi / 6))


def test_aligned_pair_has_zero_angles():
    p = Platform.droplet()
    for i in range(6):
        for j in range(6):
            theta = p.angles[i]
            phi = wrap_angle(theta + np.pi - p.angles[j])
            g = pair_geometry(p, 10.0, theta, phi)
            assert g.alpha[i, j] == pytest.approx(0.0, abs=1e-12)
            assert g.beta[i, j] == pytest.approx(0.0, abs=1e-12)
            assert g.r[i, j] == pytest.approx(10.0 - 4.0)


@settings(max_examples=40, deadline=None)
@given(pose=poses, n=ns)
def test_turning_tx_by_one_channel_permutes_the_columns(pose, n):
    m = models_on(n)
    R, theta, phi = pose
    step = 2 * np.pi / n
    L = brightness(m, R, theta, phi)
    L_turned = brightness(m, R, theta, phi + step)
    np.testing.assert_allclose(L_turned, np.roll(L, 1, axis=1), rtol=1e-9, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(pose=poses, n=ns)
def test_turning_rx_by_one_channel_permutes_the_rows(pose, n):
    # turning RX by -360/n moves TX to theta + step and turns it by the same angle
    m = models_on(n)
    R, theta, phi = pose
    step = 2 * np.pi / n
    L = brightness(m, R, theta, phi)
    L_turned = brightness(m, R, theta + step, phi + step)
    np.testing.assert_allclose(L_turned, np.roll(L, -1, axis=0), rtol=1e-9, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(pose=poses, n=ns)
def test_swapping_rx_and_tx_transposes_the_matrix(pose, n):
    # with identical sensor and emitter models, TX's view of RX is the transpose
    m = dataclasses.replace(models_on(n), emitter_model=models_on(n).sensor_model)
    R, theta, phi = pose
    theta_tx = wrap_angle(theta + np.pi - phi)   # RX's direction in TX's frame
    phi_tx = wrap_angle(-phi)                     # RX's forward axis in TX's frame
    np.testing.assert_allclose(brightness(m, R, theta_tx, phi_tx), brightness(m, R, theta, phi).T,
                               rtol=1e-9, atol=1e-12)


def test_single_pair_geometry_matches_the_full_one(published):
    rng = np.random.default_rng(3)
    R, th, ph = rng.uniform(6, 30, 50), rng.uniform(-3, 3, 50), rng.uniform(-3, 3, 50)
    i, j = rng.integers(0, 6, 50), rng.integers(0, 6, 50)
    g = pair_geometry(published.platform, R, th, ph)
    a, b, r, rhat = pair_geometry_of(published.platform, R, th, ph, i, j)
    k = np.arange(50)
    np.testing.assert_allclose(a, g.alpha[k, i, j])
    np.testing.assert_allclose(b, g.beta[k, i, j])
    np.testing.assert_allclose(r, g.r[k, i, j])
    np.testing.assert_allclose(rhat, g.r_hat[k, i, j])


def test_per_unit_gains_scale_rows_and_columns(published):
    sg = np.array([1.0, 1.2, 1, 1, 1, 0.5])
    eg = np.array([1.0, 1, 1, 2.0, 1, 1])
    m = dataclasses.replace(published, sensor_gain=sg, emitter_gain=eg)
    L0 = brightness(published, 12.0, 0.3, 2.0)
    np.testing.assert_allclose(brightness(m, 12.0, 0.3, 2.0), L0 * sg[:, None] * eg[None, :])


def test_emitter_offsets_round_trip_and_make_the_file_version_2(published):
    m = dataclasses.replace(published, emitter_offset_rad=np.deg2rad([1, -2, 0, 0.5, 0, 3.0]))
    d = m.to_dict()
    assert d["version"] == 2 and d["units"]["emitter_offset_deg"][1] == pytest.approx(-2.0)
    back = type(m).from_dict(d)
    np.testing.assert_allclose(back.emitter_offset_rad, m.emitter_offset_rad, atol=1e-15)
    assert published.to_dict()["version"] == 1 and "units" not in published.to_dict()
