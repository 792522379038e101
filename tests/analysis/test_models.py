"""Model families: published constants, breakpoints, continuity, inverses, model files."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from analysis.errors import InputError
from analysis.models import (
    Cosine, CosinePower, Exponential, InverseSquare, ModelSet, Gaussian,
    OffsetInverseSquare, PaperEmitter, PaperSensor, SqrtCosine, model_from_dict,
)


def test_published_breakpoints_match_the_paper():
    m = ModelSet.published()
    assert m.sensor_model.breakpoint == pytest.approx(0.6186, abs=1e-4)
    assert m.emitter_model.breakpoint == pytest.approx(0.7205, abs=1e-4)


def test_published_values_and_inverse():
    m = ModelSet.published()
    assert m.sensor(0.0) == pytest.approx(1.0)
    assert m.emitter(0.0) == pytest.approx(0.9375)
    assert m.sensor(1.0) == pytest.approx(1 / 8)
    assert m.emitter(1.0) == pytest.approx(1 / 4)
    assert m.amplitude(13.0) == pytest.approx(14000 / 100 - 1)
    assert m.amplitude(14.0, power=250) == pytest.approx(1100 / 100 + 12.5)
    r = np.linspace(5, 40, 50)
    np.testing.assert_allclose(m.inverse_amplitude(m.amplitude(r)), r, rtol=1e-12)
    np.testing.assert_allclose(m.inverse_amplitude(m.amplitude(r, 250), 250), r, rtol=1e-12)
    # the paper rounds sqrt(14000) to 118
    assert m.inverse_amplitude(139.0) == pytest.approx(118 / np.sqrt(140) + 3, rel=3e-3)


def test_inverse_is_nan_where_no_distance_gives_the_intensity():
    amp = OffsetInverseSquare(1100.0, 4.0, 12.5)
    assert np.isnan(amp.inverse(10.0))
    assert np.isnan(amp.inverse(12.5))
    assert np.isfinite(amp.inverse(13.0))


def test_unknown_power_is_a_clear_error():
    with pytest.raises(InputError, match="power 200"):
        ModelSet.published().amplitude(10.0, power=200)


@settings(max_examples=60, deadline=None)
@given(c0=st.floats(0.5, 2.0), c4=st.floats(0.2, 3.0), frac=st.floats(0.05, 0.9))
def test_sensor_branches_meet_at_the_breakpoint(c0, c4, frac):
    # choose k so that a breakpoint exists: k <= c0^2 / (4 c4)
    k = frac * c0 * c0 / (4 * c4)
    s = PaperSensor(c0, c4, k)
    b = s.breakpoint
    inner = c0 - c4 * b ** 4
    outer = k / b ** 4
    assert inner == pytest.approx(outer, rel=1e-7)
    eps = 1e-9
    assert s(b - eps) == pytest.approx(s(b + eps), rel=1e-6)


@settings(max_examples=60, deadline=None)
@given(c0=st.floats(0.5, 1.5), c2=st.floats(0.0, 1.0), c4=st.floats(0.5, 2.0), frac=st.floats(0.05, 0.9))
def test_emitter_branches_meet_at_the_breakpoint(c0, c2, c4, frac):
    # the inner branch's b^4 * E peaks somewhere; take k a fraction of that peak
    v = np.linspace(1e-3, 3, 4000)
    k = frac * float(np.max(v * v * (c0 + c2 * v - c4 * v * v)))
    e = PaperEmitter(c0, c2, c4, k)
    b = e.breakpoint
    assert c0 + c2 * b ** 2 - c4 * b ** 4 == pytest.approx(k / b ** 4, rel=1e-6)
    assert e(b - 1e-9) == pytest.approx(e(b + 1e-9), rel=1e-5)


def test_a_model_whose_branches_never_meet_is_rejected():
    with pytest.raises(InputError, match="never meet"):
        PaperSensor(1.0, 1.0, 1.0).breakpoint
    with pytest.raises(InputError, match="sensor"):
        model_from_dict({"family": "paper-sensor", "params": {"c0": 1, "c4": 1, "k": 1}}, "sensor")


def test_models_take_complex_input_for_complex_step_derivatives():
    s = PaperSensor()
    h = 1e-30
    for a in (0.3, -0.3, 0.9, -1.4):
        d_cs = np.imag(s(a + 1j * h)) / h
        d_fd = (s(a + 1e-6) - s(a - 1e-6)) / 2e-6
        assert d_cs == pytest.approx(d_fd, rel=1e-5)


def test_stand_ins():
    x = np.array([0.0, np.pi / 3, np.pi / 2 + 0.1, np.pi])
    np.testing.assert_allclose(Cosine()(x), [1.0, 0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(SqrtCosine()(x), [1.0, np.sqrt(0.5), 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(CosinePower(2.0, 3.0)(x), [2.0, 2 * 0.125, 0.0, 0.0], atol=1e-12)
    r = np.array([5.0, 10.0, 20.0])
    for amp in (InverseSquare(900.0), Exponential(500.0, 4.0)):
        np.testing.assert_allclose(amp.inverse(amp(r)), r, rtol=1e-12)


def test_noise_model():
    assert Gaussian(2.0)(100.0) == pytest.approx(2.0)
    assert Gaussian(2.0, 0.5)(8.0) == pytest.approx(np.sqrt(4 + 4))
    with pytest.raises(InputError):
        Gaussian.from_dict({"sigma": -1})


def test_model_set_round_trips_through_json(tmp_path):
    m = ModelSet.published()
    d = m.to_dict()
    d["units"] = {"sensor_gain": [1, 1.1, 0.9, 1, 1, 1], "sensor_offset_deg": [1, 0, 0, 0, 0, -1]}
    p = tmp_path / "models.json"
    p.write_text(json.dumps(d))
    m2 = ModelSet.load(p)
    assert m2.sensor_gain[1] == pytest.approx(1.1)
    assert m2.emitter_gain is None
    assert np.rad2deg(m2.sensor_offset_rad[0]) == pytest.approx(1.0)
    assert m2.to_dict()["amplitude"] == d["amplitude"]


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["sensor"]["params"].__setitem__("c0", float("nan")), "NaN"),
    (lambda d: d.__setitem__("emitter", {"family": "nope", "params": {}}), "unknown family"),
    (lambda d: d.pop("amplitude"), "missing 'amplitude'"),
    (lambda d: d["amplitude"].__setitem__("300", d["amplitude"]["255"]), "outside 0-255"),
    (lambda d: d["sensor"]["params"].__setitem__("q", 1.0), "unknown parameter"),
])
def test_bad_model_files_are_rejected_with_the_problem_named(tmp_path, mutate, message):
    d = ModelSet.published().to_dict()
    mutate(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=message):
        ModelSet.load(p)


def test_unreadable_model_file(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        ModelSet.load(tmp_path / "missing.json")
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        ModelSet.load(p)


def test_breakpoints_are_solved_once_per_model(monkeypatch):
    calls = []
    roots = np.roots

    def counted(c):
        calls.append(1)
        return roots(c)

    monkeypatch.setattr(np, "roots", counted)
    s, e = PaperSensor(1.0, 1.2, 0.1), PaperEmitter()
    x = np.linspace(-2, 2, 101)
    for _ in range(5):
        s(x), e(x), s.value_and_slope(x), e.value_and_slope(x)
    assert len(calls) == 2
    assert s.breakpoint == pytest.approx(((1 - np.sqrt(1 - 4 * 1.2 * 0.1)) / 2.4) ** 0.25, rel=1e-12)


def test_a_subclass_that_changes_the_function_gets_the_complex_step_slope():
    """value_and_slope follows __call__: a subclass with its own __call__ and no slope of its
    own is differentiated through that __call__, never by the parent's closed form."""
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Held(OffsetInverseSquare):
        def __call__(self, r):
            return self.a / np.maximum(np.real(np.asarray(r)) - self.r0, 2.0) ** 2 + self.c

    m = Held(1000.0, 3.0, 0.0)
    r = np.array([4.0, 4.5, 6.0, 10.0])
    v, d = m.value_and_slope(r)
    np.testing.assert_allclose(v, m(r))
    np.testing.assert_allclose(d, [0.0, 0.0, -2000.0 / 27, -2000.0 / 343], rtol=1e-9, atol=1e-12)
    v, d = OffsetInverseSquare(1000.0, 3.0, 0.0).value_and_slope(r)
    np.testing.assert_allclose(d, -2000.0 / (r - 3.0) ** 3, rtol=1e-12)


@pytest.mark.parametrize("model", [SqrtCosine(0.9), CosinePower(1.1, 2.5), InverseSquare(900.0),
                                   Exponential(500.0, 4.0)])
def test_stand_in_slopes_by_complex_step(model):
    x = np.linspace(-1.2, 1.2, 9) if model.kind == "angular" else np.linspace(4.0, 30.0, 9)
    v, d = model.value_and_slope(x)
    h = 1e-6
    np.testing.assert_allclose(v, model(x), rtol=1e-14)
    np.testing.assert_allclose(d, (model(x + h) - model(x - h)) / (2 * h), rtol=1e-6, atol=1e-8)
