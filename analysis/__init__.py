"""Geometry, models, forward model and estimators for infrared range and bearing."""

from analysis.errors import InputError

__all__ = ["InputError"]
