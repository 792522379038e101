"""The ML estimator, the Cramer-Rao bound, `estimate` and the designed calibration under the
flexible curves (a truth in none of the paper's families)."""

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from analysis import crlb
from analysis.curves import AmplitudeCurve, AngularCurve
from analysis.estimators import ml, paper
from analysis.forward import brightness
from analysis.jacobian import brightness_and_jacobian
from analysis.models import ModelSet
from analysis.platform import wrap_angle
from analysis.table import intensity_columns, read_table
from lab.cli import main

ANG = [0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 120, 140, 160, 180]


def curve_world(ang=ANG, r=np.arange(3.0, 41.0, 1.0)) -> ModelSet:
    m = ModelSet.published()
    k = np.asarray(ang, float)
    S = AngularCurve(k, np.exp(-0.5 * (k / 40.0) ** 2))
    E = AngularCurve(k, 0.6 * np.exp(-0.5 * (k / 20.0) ** 2) + 0.45 * np.exp(-0.5 * ((k - 50) / 18.0) ** 2))

    def soft(a, top):
        x = a / r ** 2
        return top * x / (top + x)

    return dataclasses.replace(
        m, sensor_model=S, emitter_model=E,
        amplitude_models={255: AmplitudeCurve(r, soft(60000.0, 3000.0)),
                          250: AmplitudeCurve(r, soft(5000.0, 600.0))},
        sensor_gain=np.linspace(0.95, 1.05, 6), sensor_offset_rad=np.deg2rad(np.linspace(-2, 2, 6)))


def test_pose_jacobian_matches_finite_differences():
    m = curve_world()
    rng = np.random.default_rng(3)
    R, th, ph = rng.uniform(8, 30, 40), rng.uniform(-np.pi, np.pi, 40), rng.uniform(-np.pi, np.pi, 40)
    lam, J = brightness_and_jacobian(m, R, th, ph)
    assert np.allclose(lam, brightness(m, R, th, ph), rtol=1e-12)
    h = 1e-6
    for k, (dR, dT, dP) in enumerate(((h, 0, 0), (0, h, 0), (0, 0, h))):
        fd = (brightness(m, R + dR, th + dT, ph + dP) - brightness(m, R - dR, th - dT, ph - dP)) / (2 * h)
        assert np.allclose(J[..., k], fd, rtol=1e-5, atol=1e-6 * np.abs(lam).max())


def test_ml_sits_near_the_bound_under_a_flexible_truth():
    m = curve_world()
    rng = np.random.default_rng(13)
    N = 300
    R = np.full(N, 13.0)
    th, ph = rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)
    L = np.maximum(brightness(m, R, th, ph) + rng.normal(0.0, 2.0, (N, 6, 6)), 0.0)
    e, p = ml.estimate(L, m), paper.estimate(L, m)
    b = crlb.bound(m, R, th, ph)
    assert np.all(np.isfinite(b.range_cm)) and np.all(b.range_cm > 0)

    def rms(x):
        return float(np.sqrt(np.nanmean(np.square(x))))

    for err, err_p, sd in ((e.range_cm - R, p.range_cm - R, b.range_cm),
                           (wrap_angle(e.bearing - th), wrap_angle(p.bearing - th), b.bearing),
                           (wrap_angle(e.heading - ph), wrap_angle(p.heading - ph), b.heading)):
        assert rms(err) / rms(sd) < 1.25
        assert rms(err) < rms(err_p)


@pytest.mark.parametrize("method", ["ml", "paper"])
def test_estimate_cli_reads_a_flexible_models_file(tmp_path, method):
    m = curve_world()
    models = tmp_path / "m.json"
    models.write_text(json.dumps(m.to_dict()))
    rng = np.random.default_rng(5)
    n = 12
    R, th, ph = rng.uniform(15, 28, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    L = np.clip(np.rint(brightness(m, R, th, ph) + rng.normal(0, 2, (n, 6, 6))), 0, 255)
    table = tmp_path / "L.csv"
    pd.DataFrame(L.reshape(n, 36), columns=intensity_columns(6)).to_csv(table, index=False)
    out = tmp_path / "est.csv"
    assert main(["estimate", str(table), "--method", method, "--models", str(models),
                 "--crlb", "-o", str(out)]) == 0
    est = pd.read_csv(out)
    ok = est["est_flag"] == "ok"
    assert ok.mean() > 0.8
    if method == "ml":
        assert np.nanmax(np.abs(est["est_range_cm"][ok] - R[ok])) < 1.0


def test_the_design_works_under_flexible_models():
    from calibration import design
    from calibration.design_state import predicted, prior_state
    from lab.calibrate import candidate_positions
    from rig.config import RigConfig
    from rig.kinematics import Kinematics

    cfg = RigConfig()
    kin = Kinematics(cfg.mount, cfg.gantry.settings)
    world = curve_world([0, 15, 30, 45, 60, 90, 120, 180], np.array([4.0, 6, 8, 10, 13, 17, 22, 28, 36]))
    state = prior_state(*candidate_positions(kin), world)   # a coarse world: few knots keep it quick
    assert state.joint.sensor.family == "curve-angular"
    theta = design.theta_from_models(state.joint, world)
    S, E, A = state.joint.models(theta)
    assert S == world.sensor_model and A[255] == world.amplitude_models[255]
    assert np.all(np.isfinite(state.info.U)) and np.any(state.info.U != 0)
    # every candidate measured once: finite predicted standard errors, halved by four times
    # the measurements (lab.calibrate.choose runs its greedy over the same information: tens of seconds
    # on the prior, too long for a unit test)
    U = state.info.U
    F = np.einsum("cmp,cmq->pq", U, U)
    once, four = predicted(state, F), predicted(state, 4.0 * F)
    for curve in ("sensor", "emitter", "amplitude.255"):
        assert np.isfinite(once["curves"][curve]) and once["curves"][curve] > 0
        assert four["curves"][curve] == pytest.approx(0.5 * once["curves"][curve], rel=1e-6)


def test_firmware_2013_runs_the_pchip_tables_firmware_models_writes(tmp_path, capsys):
    """The robot's estimator runs what `firmware-models` writes: for PCHIP curves the float32
    tables and Hermite of `firmware_pchip` (the compiled file is checked against them in
    tests/calibration/test_firmware_export_pchip.py), per-unit factors left out."""
    from analysis.estimators.firmware_functions import exported
    from droplet_firmware import range_algorithms as ra
    m = curve_world()
    models = tmp_path / "m.json"
    models.write_text(json.dumps(m.to_dict()))
    rng = np.random.default_rng(8)
    n = 30
    R, th, ph = rng.uniform(6, 30, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    L = np.clip(np.rint(brightness(m, R, th, ph) + rng.normal(0, 2, (n, 6, 6))), 0, 255)
    table = tmp_path / "L.csv"
    pd.DataFrame(L.reshape(n, 36), columns=intensity_columns(6)).to_csv(table, index=False)
    out = tmp_path / "est.csv"
    assert main(["estimate", str(table), "--method", "firmware-2013", "--models", str(models),
                 "-o", str(out)]) == 0
    assert "left out" in capsys.readouterr().err
    got = read_table(out)["est_range_cm"].to_numpy()
    res = ra.run(ra.matrix_bytes(L), 255, exported(m))
    want = np.where(res.undefined == 0, res.range_cm.astype(float), np.nan)
    np.testing.assert_array_equal(got, want)
    assert np.isfinite(got).sum() > 20
    # the robot's own constants would give other ranges
    assert not np.allclose(got, ra.run(ra.matrix_bytes(L), 255).range_cm, equal_nan=True)
