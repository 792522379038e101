"""lab.worlds: a shipped world with dotted-key overrides, written as TOML the emulator loads."""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest

from analysis.errors import InputError
from analysis.forward import brightness
from firmware_sim.physics import brightness_matrix
from firmware_sim.world import World, load_world
from lab.worlds import apply_overrides, derived_world_text, to_toml, world_models


def test_dotted_keys_and_tables_override_and_the_rest_stays():
    text = derived_world_text("droplet-2013.toml", {
        "noise.sigma": 2.4, "amplitude.255.a": 12500.0, "sensor": {"k": 0.13},
        "units.sensor_gain": [1.1, 0.9, 1.0, 1.0, 1.0, 1.0], "noise.model": "gaussian"})
    w = World.from_dict(tomllib.loads(text))
    base = World.from_dict(tomllib.loads(derived_world_text("droplet-2013.toml", {})))
    assert (w.noise.sigma, w.noise.model, w.sensor.k) == (2.4, "gaussian", 0.13)
    assert w.sensor.c4 == base.sensor.c4                      # a table merges, it does not replace
    amp = {a.power: a for a in w.amplitude}
    assert amp[255].a == 12500.0 and amp[255].r0 == {a.power: a for a in base.amplitude}[255].r0
    assert list(w.units.sensor_gain) == [1.1, 0.9, 1.0, 1.0, 1.0, 1.0]
    assert w.droplet.firmware == base.droplet.firmware


def test_round_trip_of_nested_tables_and_values():
    doc = {"seed": 3, "a": {"x": 1.5, "flag": True, "name": 'q"uote', "b": {"y": [1, 2]}},
           "empty": {}}
    assert tomllib.loads(to_toml(doc)) == doc


def test_bad_overrides_are_input_errors():
    with pytest.raises(InputError, match="is a value"):
        apply_overrides({"noise": {"sigma": 1.0}}, {"noise.sigma.x": 1})
    with pytest.raises(InputError, match="noise"):
        derived_world_text("droplet-2013.toml", {"noise.sigma": -3.0})
    with pytest.raises(InputError, match="neither a shipped world"):
        derived_world_text("no-such-world.toml", {})


def test_an_emitter_offset_turns_that_emitter_as_the_emulator_does():
    """Emitter j skewed by e_j points at phi + psi_j + e_j: the models' forward model and the
    emulator's physics agree on a world with emitter skews (and gains and sensor skews)."""
    base = load_world(None).to_dict()
    base["units"] = {**base.get("units", {}),
                     "emitter_skew_deg": [3.0, -2.0, 0.0, 4.5, -1.0, 1.5],
                     "sensor_skew_deg": [1.0, 0.0, -2.0, 0.5, 0.0, 2.0]}
    world = World.from_dict(base)
    models = world_models(world)
    rng = np.random.default_rng(4)
    R, th, ph = rng.uniform(8, 30, 60), rng.uniform(-np.pi, np.pi, 60), rng.uniform(-np.pi, np.pi, 60)
    np.testing.assert_allclose(brightness(models, R, th, ph), brightness_matrix(world, R, th, ph),
                               rtol=1e-9, atol=1e-9)
    plain = dataclasses.replace(models, emitter_offset_rad=None)
    assert np.max(np.abs(brightness(plain, R, th, ph) - brightness(models, R, th, ph))) > 1.0



def test_a_table_worlds_truth_as_models_follows_its_tables():
    """A world of tables becomes curves through the same points: the forward model agrees with
    the emulator's physics to the end slopes' difference, and exactly at the table's points."""
    from pathlib import Path
    from analysis.curves import AmplitudeCurve, AngularCurve
    world = load_world(Path(__file__).parents[2] / "data" / "worlds" / "droplet-datasheet.toml")
    models = world_models(world)
    assert isinstance(models.sensor_model, AngularCurve)
    assert all(isinstance(a, AmplitudeCurve) for a in models.amplitude_models.values())
    knots = np.radians(world.sensor.angle_deg)
    np.testing.assert_allclose(models.sensor_model(knots), world.sensor.value(knots), atol=1e-12)
    rng = np.random.default_rng(6)
    R, th, ph = rng.uniform(10, 30, 200), rng.uniform(-np.pi, np.pi, 200), rng.uniform(-np.pi, np.pi, 200)
    truth = brightness_matrix(world, R, th, ph)
    assert np.max(np.abs(brightness(models, R, th, ph) - truth)) < 2e-3 * truth.max()
