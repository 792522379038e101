"""calibration.joint: the joint model's entries grouped by pose share their Jacobian rows."""

from __future__ import annotations

import dataclasses

import numpy as np

from analysis.models import ModelSet
from calibration.families import amplitude_component, emitter_component, sensor_component
from calibration.joint import JointModel
from calibration.samples import build_samples
from calibration.synthetic import amplitude_poses, sensor_poses, simulate


def _samples(repeats: int):
    truth = ModelSet.published()
    psi = np.degrees(truth.platform.angles)
    rng = np.random.default_rng(3)
    frames = [simulate(truth, sensor_poses(psi, step_deg=9.0), rng, repeats=repeats),
              simulate(truth, amplitude_poses(psi, step_cm=1.0, pairs=[(0, 0), (2, 3)]), rng,
                       repeats=repeats)]
    return build_samples(frames)


def _joint(samples):
    return JointModel(samples, sensor_component(), emitter_component(),
                      {255: amplitude_component(255)}, fit_units=True, offset_gauge="free")


def _theta(joint):
    rng = np.random.default_rng(4)
    th = joint.x0.copy()
    units = joint.slices["log_g"].start
    th[units:] += rng.normal(0.0, 0.02, th.size - units)   # gains and offsets off their start
    return th


def test_repeats_share_their_pose_and_only_they_do():
    s = _samples(3)
    _, counts = np.unique(s.pose, return_counts=True)
    assert set(counts.tolist()) == {3}
    for key in np.unique(s.pose)[:50]:
        e = np.flatnonzero(s.pose == key)
        for field in (s.alpha0, s.beta, s.r, s.i, s.j, s.power):
            assert np.all(field[e] == field[e[0]])


def test_the_grouped_jacobian_is_the_whole_one_row_for_row():
    joint = _joint(_samples(3))
    rep, inv = joint.groups
    assert rep.size * 3 == inv.size
    th = _theta(joint)
    G, g_inv = joint.grouped_jacobian(th, pad=2)
    J = joint.jacobian(th)
    assert G.shape == (rep.size + 2, th.size)
    np.testing.assert_array_equal(G[:rep.size][g_inv], J)
    # and the predictions through the groups are the entries' own, bit for bit, of the fitted
    # samples and of others
    s = _samples(3)
    whole = _joint(dataclasses.replace(s, pose=None))
    assert whole.groups is None
    np.testing.assert_array_equal(joint.predict(th), whole.predict(th))
    np.testing.assert_array_equal(whole.jacobian(th), J)
    other = _samples(2)
    assert other.groups is not None
    np.testing.assert_array_equal(joint.predict(th, other),
                                  whole.predict(th, dataclasses.replace(other, pose=None)))


def test_entries_measured_once_are_not_grouped():
    joint = _joint(_samples(1))
    assert joint.groups is None
    th = _theta(joint)
    G, inv = joint.grouped_jacobian(th)
    assert inv is None
    np.testing.assert_array_equal(G, joint.jacobian(th))


def test_the_jacobian_of_curves_is_the_predictions_slope_offsets_and_gains_included():
    from calibration.families import curve_component_like

    s = _samples(1)
    fam = _joint(s)
    S0, E0, A0 = fam.models(fam.x0)
    curves = JointModel(
        s, curve_component_like(S0, "sensor", np.abs(s.alpha0)),
        curve_component_like(E0, "emitter", np.abs(s.beta)),
        {255: curve_component_like(A0[255], "amplitude", s.r, power=255)},
        fit_units=True, offset_gauge="free")
    th = _theta(curves)
    J = curves.jacobian(th)
    rng = np.random.default_rng(6)
    for k in rng.choice(th.size, 12, replace=False).tolist() + list(range(th.size - 12, th.size)):
        h = 1e-6 * max(1.0, abs(th[k]))
        up, down = th.copy(), th.copy()
        up[k] += h
        down[k] -= h
        numeric = (curves.predict(up) - curves.predict(down)) / (2 * h)
        np.testing.assert_allclose(J[:, k], numeric, rtol=1e-4, atol=1e-6 * np.abs(numeric).max())
