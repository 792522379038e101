"""The 2013 Droplet firmware's estimator as the robot computes it, as one of the host's estimators.

The computation is `droplet_firmware.range_algorithms` (cu-droplet 264557f's
``use_rnb_data`` in the AVR's single precision, slips included), the one the emulated
console prints too. This module gives it the estimators' interface: matrices L[sensor,
emitter] in counts are screened (`Flag`), rounded to the firmware's bytes and run with the
model functions the robot would carry (`functions_for`: its shipped ones, or those
`droplet-rig firmware-models` writes for a models.json). Where the C source has no defined
result the flag says which case (UNDEFINED_UNINITIALISED, UNDEFINED_NAN_ABS): the range is
NaN, the bearing and heading (well defined) are kept.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from analysis.errors import InputError
from analysis.estimators.common import (
    Estimate, Flag, as_matrices, finite_or_zero, powers_for, screen,
)
from analysis.estimators.firmware_functions import exported
from droplet_firmware import range_algorithms as ra
from droplet_firmware.range_algorithms import SHIPPED


def functions_for(models, which: str = "auto"):
    """The model functions the firmware calls: ``"shipped"`` (the 264557f definitions),
    ``"models"`` (what `droplet-rig firmware-models` writes for `models`; InputError for a
    model it cannot write), or ``"auto"``: the models' functions, except for the published
    models and for models the firmware file cannot hold, where the robot keeps its own."""
    if which == "shipped" or models is None:
        return SHIPPED
    if which == "models":
        return exported(models)
    if which != "auto":
        raise InputError(f"unknown firmware function set {which!r} (shipped, models, auto)")
    pub = _published()
    same = (models.sensor_model == pub.sensor_model and models.emitter_model == pub.emitter_model
            and models.amplitude_models == pub.amplitude_models)
    if same:
        return SHIPPED
    try:
        return exported(models)
    except InputError:          # a model the robot cannot carry: it runs its own functions
        return SHIPPED


@lru_cache(maxsize=1)
def _published():
    from analysis.models import ModelSet
    return ModelSet.published()


def estimate(L, models, power=255, functions: str = "auto") -> Estimate:
    """Range, bearing, heading as the 2013 firmware computes them, for L[sensor, emitter].

    `functions`: see `functions_for` (``"models"``: the functions of the C file that
    `droplet-rig firmware-models` writes for `models`; per-unit factors left out)."""
    if models is not None and models.platform.n != ra.N:
        raise InputError(f"the 2013 firmware estimates 6 x 6 matrices; the models' platform has "
                         f"{models.platform.n} units")
    L = as_matrices(L, ra.N)
    batch = L.shape[:-2]
    flag = screen(L, None if models is None else getattr(models, "adc_ceiling", None))
    power = powers_for(power, batch)
    res = ra.run(ra.matrix_bytes(finite_or_zero(L, flag)), power, functions_for(models, functions))
    flag = np.where(flag != Flag.OK, flag, res.undefined).astype(np.int8)
    R = res.range_cm.astype(float)
    flag = np.where((flag == Flag.OK) & ~np.isfinite(R), Flag.OUT_OF_MODEL, flag).astype(np.int8)
    screened = ~np.isin(flag, (Flag.OK, Flag.OUT_OF_MODEL, Flag.UNDEFINED_UNINITIALISED,
                               Flag.UNDEFINED_NAN_ABS))
    nan = np.float64("nan")
    return Estimate(np.where(screened, nan, R),
                    np.where(screened, nan, res.bearing.astype(float)),
                    np.where(screened, nan, res.heading.astype(float)),
                    np.where(flag == Flag.OK, res.max_s, -1),
                    np.where(flag == Flag.OK, res.max_e, -1), flag)
