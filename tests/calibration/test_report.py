"""The calibration pieces on their own: families, joint Jacobian, cuts, noise model, samples."""

import numpy as np
import pandas as pd
import pytest

import rig

from analysis.errors import InputError
from analysis.forward import brightness, pair_geometry
from analysis.models import ModelSet, PaperEmitter, PaperSensor
from analysis.platform import Platform
from analysis.table import intensity_columns
from calibration import cuts
from calibration.families import (amplitude_component, emitter_breakpoint, emitter_component,
                                  sensor_breakpoint, sensor_component)
from calibration.joint import JointModel
from calibration.noise import fit_noise
from calibration.runs import load_runs
from calibration.samples import build_samples
from calibration.synthetic import amplitude_poses, simulate


@pytest.mark.parametrize("c0,c4,k", [(1.0, 1.0, 0.125), (1.2, 1.4, 0.15), (1.0, 0.7, 0.09), (1.0, -0.5, 0.1)])
def test_sensor_breakpoint_matches_the_model(c0, c4, k):
    assert sensor_breakpoint(c0, c4, k) == pytest.approx(PaperSensor(c0, c4, k).breakpoint, rel=1e-12)


@pytest.mark.parametrize("c", [(0.9375, 0.5, 1.0, 0.25), (1.0, 0.2, 0.8, 0.3), (0.8, 0.8, 1.5, 0.2)])
def test_emitter_breakpoint_matches_the_model(c):
    assert emitter_breakpoint(*c) == pytest.approx(PaperEmitter(*c).breakpoint, rel=1e-10)


def test_breakpoint_is_continuous_where_the_branches_stop_meeting():
    # c0^2 = 4 c4 k: the branches touch; just beyond they never meet
    c4 = 1.0
    k_touch = 1.0 / (4 * c4)
    a = sensor_breakpoint(1.0, c4, k_touch * (1 - 1e-9))
    b = sensor_breakpoint(1.0, c4, k_touch * (1 + 1e-9))
    assert a == pytest.approx(b, rel=1e-3)
    S = sensor_component().build([c4, k_touch * 1.5])        # never meet: still evaluates
    assert np.all(np.isfinite(S(np.linspace(-3, 3, 61))))
    with pytest.raises(InputError, match="never meet"):
        sensor_component().build([c4, k_touch * 1.5], tolerant=False).breakpoint


def test_normalisation_is_the_papers():
    assert sensor_component().build(sensor_component().start)(0.0) == 1.0
    assert emitter_component().build(emitter_component().start)(0.0) == 0.9375


def _small_samples(truth, seed=0):
    psi = np.rad2deg(truth.platform.angles)
    poses = pd.concat([amplitude_poses(psi, 8.0, 20.0, 2.0, [(0, 0), (1, 3), (4, 5)]),
                       amplitude_poses(psi, 8.0, 12.0, 2.0, [(2, 2)], power=250, sweep="amplitude-low")])
    frame = simulate(truth, poses.reset_index(drop=True), np.random.default_rng(seed))
    return build_samples([frame])


def test_joint_jacobian_matches_finite_differences():
    s = _small_samples(ModelSet.published())
    amps = {p: amplitude_component(p, scale=5000.0) for p in (250, 255)}
    for gauge in ("free", "mean-zero"):
        jm = JointModel(s, sensor_component(), emitter_component(), amps, offset_gauge=gauge)
        rng = np.random.default_rng(1)
        x = jm.x0.copy()
        x[jm.slices["amplitude.255"]] = [14000.0, 2.5, -1.0]
        x[jm.slices["amplitude.250"]] = [1000.0, 3.0, 10.0]
        x[jm.slices["log_g"]] = rng.normal(0, 0.05, 5)
        x[jm.slices["log_h"]] = rng.normal(0, 0.05, 5)
        x[jm.slices["offset"]] = rng.normal(0, 0.03, jm.slices["offset"].stop - jm.slices["offset"].start)
        x[jm.slices["e_offset"]] = rng.normal(0, 0.03,
                                              jm.slices["e_offset"].stop - jm.slices["e_offset"].start)
        J = jm.jacobian(x)
        for k in range(x.size):
            h = 1e-5 * max(1.0, abs(x[k]))
            xp, xm = x.copy(), x.copy()
            xp[k] += h
            xm[k] -= h
            num = (jm.predict(xp) - jm.predict(xm)) / (2 * h)
            scale = max(np.abs(num).max(), 1e-9)
            # a few entries may straddle a branch point; the bulk must agree
            close = np.abs(J[:, k] - num) <= 1e-3 * scale
            assert close.mean() > 0.99, (gauge, jm.names[k])


def test_joint_predict_is_the_forward_model():
    truth = ModelSet.published()
    s = _small_samples(truth)
    amps = {p: amplitude_component(p) for p in (250, 255)}
    jm = JointModel(s, sensor_component(), emitter_component(), amps)
    x = jm.x0.copy()
    x[jm.slices["sensor"]] = [1.0, 0.125]
    x[jm.slices["emitter"]] = [0.5, 1.0, 0.25]
    x[jm.slices["amplitude.255"]] = [14000.0, 3.0, -1.0]
    x[jm.slices["amplitude.250"]] = [1100.0, 4.0, 12.5]
    rows = s.rows
    lam = np.concatenate([brightness(truth, r.range_cm, np.deg2rad(r.theta_deg), np.deg2rad(r.phi_deg),
                                     int(r.power)).reshape(-1) for r in rows.itertuples()])
    finite = np.isfinite(lam)      # at the pole (r = r0) the fit holds A at its value 0.05 cm out
    assert finite.mean() > 0.9
    np.testing.assert_allclose(jm.predict(x)[finite], lam[finite], rtol=1e-12, atol=1e-9)


def test_ceiling_from_the_pile_up():
    rng = np.random.default_rng(2)
    smooth = rng.exponential(30.0, 20000)
    assert cuts.estimate_ceiling(np.rint(smooth)).value is None
    clipped = np.minimum(np.rint(smooth + rng.normal(0, 2, smooth.size)), 150)
    assert cuts.estimate_ceiling(clipped).value == 150
    # a spread pile-up (a difference of clipped readings) is found too
    spread = np.where(smooth > 150, 180 + rng.integers(-2, 3, smooth.size), smooth)
    c = cuts.estimate_ceiling(np.rint(spread)).value
    assert c is not None and 180 <= c <= 182
    # the 2013 firmware with a noisy ADC: the pile sits a few counts below a tail of larger
    # entries (ceiling less the lowest of the background readings), and a window at the
    # maximum alone holds less than the one below it
    # (the shape measured on such a world: sigma 2.4, ceiling 193, ambient 33.7)
    counts = {159: 190, 160: 797, 161: 1246, 162: 822, 163: 300, 164: 76, 165: 6, 166: 1}
    pile = np.repeat(list(counts), list(counts.values())).astype(float)
    below = np.rint(rng.uniform(60.0, 159.0, 7000))          # ~70 a count below the pile
    c = cuts.estimate_ceiling(np.concatenate([below, pile]))
    assert c.value == 166 and c.top_density > 3 * c.below_density
    assert cuts.estimate_ceiling(np.concatenate([below, below[:3438] + 3])).value is None
    assert cuts.margin(180.0, 2.0) == pytest.approx(9.0)


def test_noise_model_chooses_constant_or_shot():
    rng = np.random.default_rng(3)
    lam = rng.uniform(5, 150, 20000)
    const = fit_noise(rng.normal(0, 2.0, lam.size), lam)
    assert const.model == "constant"
    assert const.sigma == pytest.approx(2.0, rel=0.03)
    assert const.p_value > 1e-3
    shot = fit_noise(rng.normal(0, np.sqrt(1.0 + 0.1 * lam)), lam)
    assert shot.model == "shot"
    assert shot.sigma == pytest.approx(1.0, rel=0.15)
    assert shot.shot == pytest.approx(0.1, rel=0.1)
    biased = fit_noise(rng.normal(0.5, 2.0, lam.size), lam)
    assert biased.p_value < 1e-6
    qq = const.to_dict()["qq"]
    assert len(qq["theoretical"]) == len(qq["sample"])
    assert np.corrcoef(qq["theoretical"], qq["sample"])[0, 1] > 0.999


def test_samples_use_the_real_pose_not_the_request():
    truth = ModelSet.published()
    s0 = _small_samples(truth)
    frame = simulate(truth, s0.rows.assign(point=None, repeat=None).drop(columns=["point", "repeat", "run"]),
                     np.random.default_rng(4))
    frame["req_range_cm"] = frame["range_cm"] + 5.0
    frame["req_theta_deg"] = 0.0
    s = build_samples([frame])
    g = pair_geometry(Platform.droplet(), frame["range_cm"].to_numpy(), np.deg2rad(frame["theta_deg"].to_numpy()),
                      np.deg2rad(frame["phi_deg"].to_numpy()))
    np.testing.assert_allclose(s.r, g.r.reshape(-1))
    np.testing.assert_allclose(s.alpha0, g.alpha.reshape(-1))
    np.testing.assert_allclose(s.beta, g.beta.reshape(-1))
    assert s.n_entries == 36 * len(frame)


def test_samples_drop_failed_spurious_and_nan():
    truth = ModelSet.published()
    s0 = _small_samples(truth)
    frame = simulate(truth, s0.rows.drop(columns=["point", "repeat", "run"]), np.random.default_rng(5))
    frame.loc[0, "status"] = "failed"
    frame.loc[1, "spurious"] = True
    frame["l_s0_e0"] = frame["l_s0_e0"].astype(float)
    frame.loc[2, "l_s0_e0"] = np.nan
    s = build_samples([frame])
    assert s.dropped["failed"] == 1 and s.dropped["spurious"] == 1
    assert s.dropped["not_finite_entries"] == 1
    assert s.n_entries == 36 * (len(frame) - 2) - 1


def test_samples_reject_bad_columns():
    frame = pd.DataFrame({"status": ["ok"], "range_cm": [10.0], "theta_deg": [0.0], "phi_deg": [180.0]})
    with pytest.raises(InputError, match="missing intensity column"):
        build_samples([frame])
    frame = frame.assign(**{c: 1 for c in intensity_columns()}, theta_deg=["x"])
    with pytest.raises(InputError, match="theta_deg is not numeric"):
        build_samples([frame])
    good = frame.assign(theta_deg=[0.0])
    assert build_samples([good.assign(power=[250])]).powers == [250]
    for bad in (70000, -1, 2.5, np.nan):     # entries keep the power in 16 bits: bytes only
        with pytest.raises(InputError, match="integer power bytes"):
            build_samples([good.assign(power=[bad])])


def test_load_runs_errors(tmp_path):
    with pytest.raises(InputError, match="no such run directory"):
        load_runs([tmp_path / "missing"], rig.load_run)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a run directory"):
        load_runs([tmp_path / "empty"], rig.load_run)
    with pytest.raises(InputError, match="no run directories"):
        load_runs([], rig.load_run)
