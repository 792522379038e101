"""`droplet-rig firmware-models`: the generated C defines the four functions of 264557f's
Range_Algorithms.c, and compiled (with the machine's cc, against the project's harness) it
computes what the Python models and ``--method firmware-2013 --models`` compute."""

import dataclasses
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from analysis.errors import InputError
from analysis.estimators import firmware2013 as fw
from analysis.estimators.firmware_functions import exported
from analysis.models import (Cosine, CosinePower, Exponential, InverseSquare, Model, ModelSet,
                             OffsetInverseSquare, PaperEmitter, PaperSensor, SqrtCosine)
from calibration.firmware_export import FUNCTIONS, c_source
from droplet_firmware import range_algorithms as ra
from lab.cli import main

HARNESS = Path(__file__).with_name("firmware_models_harness.c")
F = np.float32


@dataclass(frozen=True)
class Tabulated(Model):
    """A stand-in for a tabulated (flexible) angular model: linear between its knots."""

    scale: float = 1.0
    family: ClassVar[str] = "test-table"
    kind: ClassVar[str] = "angular"

    def knots(self):
        xs = np.linspace(0.0, 3.2, 17)
        return xs, self.scale * np.exp(-xs ** 2)

    def __call__(self, x):
        xs, ys = self.knots()
        return np.interp(np.abs(x), xs, ys)

    def firmware_table(self):
        xs, ys = self.knots()
        return xs, ys, "linear"


@dataclass(frozen=True)
class Opaque(Model):
    family: ClassVar[str] = "opaque"
    kind: ClassVar[str] = "angular"

    def __call__(self, x):
        return np.cos(x)


def model_sets():
    pub = ModelSet.published()
    fitted = dataclasses.replace(
        pub, sensor_model=PaperSensor(c0=0.97, c4=0.9, k=0.13),
        emitter_model=PaperEmitter(c0=0.95, c2=0.45, c4=1.05, k=0.26),
        amplitude_models={255: OffsetInverseSquare(a=13100.0, r0=2.7, c=-0.4),
                          250: OffsetInverseSquare(a=1210.0, r0=3.6, c=11.0)},
        sensor_gain=np.linspace(0.9, 1.1, 6))
    stand_ins = dataclasses.replace(
        pub, sensor_model=CosinePower(scale=1.02, m=1.7), emitter_model=SqrtCosine(scale=0.98),
        amplitude_models={255: InverseSquare(a=15000.0), 200: Exponential(a=900.0, s=6.0)})
    cosine = dataclasses.replace(pub, sensor_model=Cosine(scale=1.0),
                                 emitter_model=Tabulated(scale=0.9))
    return {"published": pub, "fitted": fitted, "stand-ins": stand_ins, "table": cosine}


def build(cc, models, tmp_path, name):
    src = tmp_path / f"{name}.c"
    src.write_text(c_source(models))
    exe = tmp_path / name
    subprocess.run([cc, "-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Werror",
                    str(HARNESS), str(src), "-o", str(exe), "-lm"], check=True)
    return exe


def call(exe, lines):
    out = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True,
                         text=True, check=True).stdout.split()
    return np.array([float.fromhex(v) for v in out], dtype=F)


def grids(models):
    a = np.linspace(-np.pi, np.pi, 1441).astype(F)
    for m in (models.sensor_model, models.emitter_model):
        bp = getattr(m, "breakpoint", None)
        if bp is not None:
            b = F(bp)
            a = np.concatenate([a, [b, np.nextafter(b, F(0)), np.nextafter(b, F(9)), -b]]).astype(F)
    r = np.linspace(0.0, 60.0, 601).astype(F)
    v = np.concatenate([np.linspace(-5.0, 400.0, 811), [12.5, 11.0, -1.0, -0.4]]).astype(F)
    return a, r, v


def ulps(x, y):
    """Distance in float32 steps (NaN with NaN and equal infinities: 0)."""
    x, y = np.asarray(x, F), np.asarray(y, F)
    same = (x == y) | (np.isnan(x) & np.isnan(y))
    xi = x.view(np.int32).astype(np.int64)
    yi = y.view(np.int32).astype(np.int64)
    xi = np.where(xi < 0, -(xi & 0x7FFFFFFF), xi)
    yi = np.where(yi < 0, -(yi & 0x7FFFFFFF), yi)
    return np.where(same, 0, np.abs(xi - yi))


@pytest.mark.parametrize("which", ["published", "fitted", "stand-ins", "table"])
def test_compiled_file_equals_the_python_functions(cc, tmp_path, which):
    models = model_sets()[which]
    exe = build(cc, models, tmp_path, which.replace("-", "_"))
    fns = exported(models)
    a, r, v = grids(models)
    hx = [float(x).hex() for x in a]
    got_s = call(exe, [f"S {x}" for x in hx])
    got_e = call(exe, [f"E {x}" for x in hx])
    # libm's cosf/powf/expf/logf and numpy's may differ in the last bit; the rest is exact
    libm = which == "stand-ins" or which == "table"
    tol = 4 if libm else 0
    assert ulps(got_s, fns.sensor(a)).max() <= tol
    assert ulps(got_e, fns.emitter(a)).max() <= tol
    # against the models themselves (float64), to single precision
    for got, model in ((got_s, models.sensor_model), (got_e, models.emitter_model)):
        want = np.real(model(a.astype(float)))
        np.testing.assert_allclose(got, want, rtol=3e-6, atol=3e-7)
    for p in models.powers:
        got_a = call(exe, [f"A {float(x).hex()} {p}" for x in r])
        got_i = call(exe, [f"I {float(x).hex()} {p}" for x in v])
        assert ulps(got_a, fns.amplitude(r, p)).max() <= tol
        assert ulps(got_i, fns.inverse(v, p)).max() <= tol
        want_a = models.amplitude(r.astype(float), p)
        want_i = models.inverse_amplitude(v.astype(float), p)
        # the domains' ends (r0, c) rounded to float32 may fall either side of a grid point there
        amp = models.amplitude_models[p]
        near_r = np.abs(r - getattr(amp, "r0", np.inf)) < 1e-5
        near_v = np.abs(v - getattr(amp, "c", 0.0)) < 1e-5
        assert np.array_equal(np.isnan(got_i)[~near_v], np.isnan(want_i)[~near_v])
        assert np.array_equal(np.isinf(got_a)[~near_r], np.isinf(want_a)[~near_r])
        want_a, want_i = np.where(near_r, np.nan, want_a), np.where(near_v, np.nan, want_i)
        fin = np.isfinite(want_a) & (np.abs(want_a) < 1e30)
        np.testing.assert_allclose(got_a[fin], want_a[fin], rtol=3e-6)
        fin = np.isfinite(want_i)
        np.testing.assert_allclose(got_i[fin], want_i[fin], rtol=3e-6)


def test_the_file_defines_exactly_the_four_functions_and_says_what_it_leaves_out():
    text = c_source(model_sets()["fitted"])
    for sig in FUNCTIONS:
        assert text.count(sig + "\n{") == 1
    assert text.count("\n{") == 4                  # no other function
    assert "left out" in text and "sensor_gain" in text
    assert "if (power == 250)" in text and "if (power == 255)" in text
    table = c_source(model_sets()["table"])
    assert "RNB_PROGMEM" in table and "emitter_table_x[17]" in table


def test_a_model_kind_without_a_firmware_form_is_one_clear_error():
    models = dataclasses.replace(ModelSet.published(), sensor_model=Opaque())
    with pytest.raises(InputError, match="cannot write the 'opaque' model"):
        c_source(models)
    # the estimator: an explicit --models says so; the default keeps the robot's own functions
    with pytest.raises(InputError, match="opaque"):
        fw.estimate(np.full((6, 6), 50.0), models, functions="models")
    assert fw.functions_for(models).name == "shipped"


def test_cli_writes_refuses_to_overwrite_and_notes_the_left_out_factors(tmp_path, capsys):
    mfile = tmp_path / "models.json"
    mfile.write_text(json.dumps(model_sets()["fitted"].to_dict()))
    out = tmp_path / "rnb_models.c"
    assert main(["firmware-models", str(mfile), "-o", str(out)]) == 0
    assert "left out" in capsys.readouterr().err
    assert out.read_text() == c_source(model_sets()["fitted"], "models.json")
    assert main(["firmware-models", str(mfile), "-o", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    capsys.readouterr()
    assert main(["-q", "firmware-models", str(mfile), "-o", str(out), "--force"]) == 0
    assert capsys.readouterr().err == ""                      # -q: errors only
    assert main(["firmware-models", str(tmp_path / "none.json"), "-o", str(tmp_path / "x.c")]) == 2


def test_estimate_with_models_uses_the_file_functions_and_says_so(tmp_path, capsys):
    import pandas as pd
    from analysis.forward import brightness
    models = model_sets()["fitted"]
    mfile = tmp_path / "models.json"
    mfile.write_text(json.dumps(models.to_dict()))
    rng = np.random.default_rng(3)
    L = np.clip(np.round(brightness(models, rng.uniform(6, 30, 20), rng.uniform(-3, 3, 20),
                                    rng.uniform(-3, 3, 20))), 0, 255)
    cols = {f"l_s{i}_e{j}": L[:, i, j] for i in range(6) for j in range(6)}
    src = tmp_path / "t.csv"
    pd.DataFrame(cols).to_csv(src, index=False)
    out = tmp_path / "est.csv"
    assert main(["estimate", str(src), "--method", "firmware-2013", "--models", str(mfile),
                 "-o", str(out)]) == 0
    assert "left out" in capsys.readouterr().err
    got = pd.read_csv(out)["est_range_cm"].to_numpy()
    want = ra.run(ra.matrix_bytes(L), 255, exported(models)).range_cm.astype(float)
    np.testing.assert_allclose(got, want, rtol=1e-12, equal_nan=True)
