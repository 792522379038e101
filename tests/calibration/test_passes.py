"""calibration.passes: the rule that lets an observation member go on after its first pass."""

from types import SimpleNamespace

from calibration import passes


def _state(success, chi2, forced=False):
    return SimpleNamespace(result=SimpleNamespace(success=success, reduced_chi2=chi2), forced=forced)


def test_a_member_goes_on_when_converged_fitting_to_noise_or_forced():
    assert passes._going_on(_state(True, 30.0))
    assert passes._going_on(_state(False, 1.01))           # slow on the curves, not wrong
    assert not passes._going_on(_state(False, passes.FITS_TO_NOISE_CHI2 + 0.5))   # the wrong model
    assert passes._going_on(_state(False, 55.0, forced=True))
