"""`droplet-rig firmware-models` for the flexible curves (curve-angular, curve-amplitude): the
generated C's PCHIP tables, compiled with the machine's cc against the project's harness,
equal the float32 numpy programs bit for bit, the float64 `analysis.curves` models to single
precision, and ``estimate --method firmware-2013 --models`` equals the firmware's arithmetic
run on the compiled functions."""

import dataclasses
import json
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.curves import AmplitudeCurve, AngularCurve, amplitude_curve_of
from analysis.estimators import firmware2013 as fw
from analysis.estimators.firmware_functions import exported
from analysis.estimators.firmware_pchip import NEWTON_STEPS, PchipAmplitudeCurve
from analysis.forward import brightness
from analysis.models import ModelSet, OffsetInverseSquare
from analysis.table import intensity_columns, read_table
from calibration.firmware_export import FUNCTIONS, c_source
from droplet_firmware import range_algorithms as ra
from lab.cli import main

HARNESS = Path(__file__).with_name("firmware_models_harness.c")
F = np.float32
EPS = 2.0 ** -24


def curve_models() -> ModelSet:
    """Curve models as the calibration fits them: angular knots on a grid with a finer front,
    amplitude curves at both powers (one through a parametric law, with a flat top)."""
    m = ModelSet.published()
    ang = np.array([0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 120, 140, 160, 180], float)
    S = AngularCurve(ang, np.exp(-0.5 * (ang / 40.0) ** 2))
    E = AngularCurve(ang, 0.6 * np.exp(-0.5 * (ang / 20.0) ** 2)
                     + 0.45 * np.exp(-0.5 * ((ang - 50.0) / 18.0) ** 2))
    r = np.arange(3.0, 41.0, 1.0)
    a255 = AmplitudeCurve(r, 60000.0 * 3000.0 / (3000.0 * r ** 2 + 60000.0))
    v250 = np.minimum(amplitude_curve_of(OffsetInverseSquare(a=1100.0, r0=4.0, c=12.5),
                                         np.r_[3.0, 4.5, np.arange(5.0, 36.0, 1.5)]).values, 400.0)
    a250 = AmplitudeCurve(np.r_[3.0, 4.5, np.arange(5.0, 36.0, 1.5)], v250)
    return dataclasses.replace(m, sensor_model=S, emitter_model=E,
                               amplitude_models={255: a255, 250: a250},
                               sensor_gain=np.linspace(0.95, 1.05, 6))


@pytest.fixture(scope="module")
def compiled(cc, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pchip")
    src = tmp / "rnb_models.c"
    src.write_text(c_source(curve_models()))
    exe = tmp / "rnb_models"
    subprocess.run([cc, "-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Werror",
                    str(HARNESS), str(src), "-o", str(exe), "-lm"], check=True)
    return exe


def call(exe, op, xs, power=None):
    tail = "" if power is None else f" {power}"
    lines = "\n".join(f"{op} {float(x).hex()}{tail}" for x in np.ravel(xs)) + "\n"
    out = subprocess.run([str(exe)], input=lines, capture_output=True, text=True,
                         check=True).stdout.split()
    return np.array([float.fromhex(v) for v in out], dtype=F).reshape(np.shape(xs))


def same_bits(x, y) -> bool:
    x, y = np.asarray(x, F), np.asarray(y, F)
    return bool(np.all((x == y) | (np.isnan(x) & np.isnan(y))))


def between(knots):
    k = np.asarray(knots, float)
    return np.concatenate([k, 0.5 * (k[1:] + k[:-1]), k[:-1] + 0.01 * np.diff(k),
                           k[1:] - 0.01 * np.diff(k)])


def angle_points(model, rng):
    k = np.deg2rad(between(model.knots))
    return np.concatenate([k, -k, rng.uniform(-np.pi, np.pi, 3000), [F(np.pi), -F(np.pi)],
                           rng.uniform(-25.0, 25.0, 500), [np.nan, np.inf, -np.inf]]).astype(F)


def test_the_file_holds_the_pchip_tables_in_program_memory():
    text = c_source(curve_models())
    for sig in FUNCTIONS:
        assert text.count(sig + "\n{") == 1
    assert text.count("\n{") == 4                  # the search and Hermite are inline
    for table in ("sensor_table", "emitter_table"):
        for col in "xyd":
            assert f"static const float {table}_{col}[15] RNB_PROGMEM" in text
    for col in "xyd":
        assert f"static const float amplitude_255_{col}[38] RNB_PROGMEM" in text
        assert f"static const float amplitude_250_{col}[23] RNB_PROGMEM" in text
    assert f"k < {NEWTON_STEPS}" in text


def test_compiled_angular_curves_equal_numpy_bit_for_bit_and_the_curves_to_single_precision(compiled):
    models, fns = curve_models(), exported(curve_models())
    rng = np.random.default_rng(11)
    for op, model, fn in (("S", models.sensor_model, fns.sensor),
                          ("E", models.emitter_model, fns.emitter)):
        a = angle_points(model, rng)
        got = call(compiled, op, a)
        assert a.size > 3500 and same_bits(got, fn(a))
        assert np.isnan(got[-3:]).all()            # NaN passes through; infinities have no angle
        fin = np.isfinite(a)
        want = model(a[fin].astype(float))
        err = np.abs(got[fin] - want)
        top = max(model.values)
        inside = np.abs(a[fin]) <= F(np.pi)
        # inside +-pi: a few float32 steps of the curve's top, or 3e-5 of the value (the
        # knots' float32 rounding times a steep relative slope where the curve is small)
        assert np.all(err[inside] <= 4 * EPS * top + 3e-5 * np.abs(want[inside]))
        # beyond: wrapped in float32, so the angle's own rounding (a step of |a| + pi) counts
        slope = np.max(np.abs(model.knot_slopes))
        wrap_tol = 4 * EPS * top + 2 * slope * np.spacing(np.abs(a[fin]) + F(np.pi))
        assert np.all(err[~inside] <= wrap_tol[~inside])


def test_compiled_amplitude_curves_and_inverse_equal_numpy_bit_for_bit(compiled):
    models, fns = curve_models(), exported(curve_models())
    rng = np.random.default_rng(12)
    for p, amp in models.amplitude_models.items():
        r = np.concatenate([between(amp.knots), rng.uniform(-2.0, 70.0, 3000),
                            [0.0, -1.0, 1e30, np.inf, np.nan]]).astype(F)
        got = call(compiled, "A", r, p)
        assert same_bits(got, fns.amplitude(r, p))
        want = np.full(r.shape, np.nan)
        want[~np.isnan(r)] = models.amplitude(r[~np.isnan(r)].astype(float), p)
        assert np.all(got[r <= F(amp.knots[0])] == F(amp.values[0]))        # held closer in
        fin = np.isfinite(want) & (want > 1e-30)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-6)
        y = np.asarray(amp.values)
        v = np.concatenate([between(y[::-1]), rng.uniform(-5.0, 1.1 * y[0], 3000),
                            np.geomspace(1e-3, y[-1], 300), [0.0, -1.0, np.inf, np.nan]]).astype(F)
        got_i = call(compiled, "I", v, p)
        assert same_bits(got_i, fns.inverse(v, p))
        want_i = models.inverse_amplitude(v.astype(float), p)
        # float32 values at a flat stretch (the 250 curve's top) have no single distance
        flat = np.isin(v, F(y[np.r_[np.diff(y) == 0, False] | np.r_[False, np.diff(y) == 0]]))
        top = v == F(y[0])
        assert np.array_equal(np.isnan(got_i)[~top], np.isnan(want_i)[~top])
        ok = np.isfinite(want_i) & ~flat & ~top
        np.testing.assert_allclose(got_i[ok], want_i[ok], rtol=1e-6)


def test_the_inverse_is_accurate_against_the_hosts_float64_inverse_on_random_curves():
    """Random monotone curves (flat stretches included): 8 safeguarded Newton steps in float32
    against `AmplitudeCurve.inverse` (float64 bisection), away from the values of the flat
    stretches, where no single distance exists."""
    rng = np.random.default_rng(5)
    errs = []
    for k in range(40):
        r = np.unique(np.round(np.sort(rng.uniform(2.0, 45.0, rng.integers(4, 40))), 2))
        y = np.sort(rng.uniform(0.0, 4000.0, r.size))[::-1]
        if k % 3 == 0:
            y[:3] = y[0]
        if k % 5 == 0:
            y[-2:] = y[-2]
        curve = AmplitudeCurve(r, y)
        lam = rng.uniform(y[-1], y[0], 2000).astype(F)
        ys = F(y)
        near = np.any(np.abs(lam[:, None] - ys[None, :]) <= 4 * np.spacing(ys)[None, :], axis=1)
        lam = lam[~near]
        got = PchipAmplitudeCurve(curve).inverse(lam)
        want = curve.inverse(lam.astype(float))
        errs.append(np.abs(got - want) / want)
    e = np.concatenate(errs)
    assert e.size > 70000
    assert np.quantile(e, 0.999) < 2e-6 and np.quantile(e, 0.99) < 5e-7
    assert e.max() < 1e-3      # where a slope of 0 at a knot makes the curve nearly flat


class CompiledFunctions:
    """The four functions the firmware calls, answered by the compiled generated file."""

    integer_abs = False
    name = "models"

    def __init__(self, exe):
        self.exe = exe

    def sensor(self, a):
        return call(self.exe, "S", np.asarray(a, F))

    def emitter(self, b):
        return call(self.exe, "E", np.asarray(b, F))

    def inverse(self, x, power):
        return call(self.exe, "I", np.asarray(x, F), int(power))


def matrices(models, power, n, seed):
    rng = np.random.default_rng(seed)
    R, th, ph = rng.uniform(4.0, 35.0, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    L = np.clip(np.rint(brightness(models, R, th, ph, power) + rng.normal(0.0, 2.0, (n, 6, 6))), 0, 255)
    edges = np.zeros((5, 6, 6))
    edges[0] = 255.0                               # contact range: equal totals
    edges[2, 1, 4] = 40.0                          # a lone entry
    edges[3] = 8.0                                 # just above the noise threshold
    edges[4, :, 2] = 7.0                           # at it
    return np.concatenate([L, edges])


@pytest.mark.parametrize("power", [255, 250])
def test_estimate_with_curve_models_equals_the_firmware_on_the_compiled_functions(compiled, power):
    models = curve_models()
    L = matrices(models, power, 150, seed=power)
    est = fw.estimate(L, models, power=power, functions="models")
    res = ra.run(ra.matrix_bytes(L), power, CompiledFunctions(compiled))
    R = res.range_cm.astype(float)
    assert np.isfinite(est.range_cm).sum() > 100
    np.testing.assert_array_equal(est.range_cm, np.where(np.isfinite(est.range_cm), R, np.nan))
    assert np.array_equal(np.isfinite(est.range_cm), np.isfinite(R) & (res.undefined == 0))
    kept = np.isfinite(est.bearing)               # the all-zero matrix is screened out
    assert kept.sum() == L.shape[0] - 1
    np.testing.assert_array_equal(est.bearing[kept], res.bearing[kept].astype(float))
    np.testing.assert_array_equal(est.heading[kept], res.heading[kept].astype(float))


def test_estimate_cli_with_a_curve_models_file_equals_the_compiled_functions(compiled, tmp_path, capsys):
    models = curve_models()
    mfile = tmp_path / "models.json"
    mfile.write_text(json.dumps(models.to_dict()))
    L = np.concatenate([matrices(models, 255, 20, seed=1), matrices(models, 250, 20, seed=2)])
    power = np.repeat([255, 250], 25)
    table = tmp_path / "L.csv"
    df = pd.DataFrame(L.reshape(-1, 36), columns=intensity_columns(6))
    df["power"] = power
    df.to_csv(table, index=False)
    out = tmp_path / "est.csv"
    assert main(["estimate", str(table), "--method", "firmware-2013", "--models", str(mfile),
                 "-o", str(out)]) == 0
    assert "left out" in capsys.readouterr().err
    got = read_table(out)
    res = ra.run(ra.matrix_bytes(L), power, CompiledFunctions(compiled))
    R = np.where(res.undefined == 0, res.range_cm.astype(float), np.nan)
    np.testing.assert_array_equal(got["est_range_cm"].to_numpy(), R)
    assert np.isfinite(R).sum() > 30
