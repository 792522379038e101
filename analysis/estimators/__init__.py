"""Range, bearing and heading estimators. ``ESTIMATORS`` maps a method name to its function
``estimate(L, models, power=255) -> Estimate``."""

from analysis.estimators import firmware2013, ml, paper
from analysis.estimators.common import FLAG_NAMES, Estimate, Flag

ESTIMATORS = {
    "paper": paper.estimate,
    "firmware-2013": firmware2013.estimate,
    "ml": ml.estimate,
}

__all__ = ["ESTIMATORS", "Estimate", "Flag", "FLAG_NAMES"]
