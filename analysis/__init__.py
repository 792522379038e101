"""Geometry, models, forward model and estimators for infrared range and bearing.

Importing it changes nothing in the process (no allocator, thread-pool or plotting-backend
setting); the command-line entry points set what they need (docs/architecture.md).
"""

from analysis.errors import InputError

__all__ = ["InputError"]
