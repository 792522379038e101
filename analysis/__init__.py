"""Geometry, models, forward model and estimators for infrared range and bearing."""

from analysis.allocator import keep_freed_memory
from analysis.errors import InputError

keep_freed_memory()

__all__ = ["InputError"]
