"""The gantry's firmware: GRBL 1.1h, now the ``firmware_sim.grbl`` package (one module a
GRBL source file); this module keeps the old import path."""

from .grbl import BANNER, Build, Gantry

__all__ = ["Gantry", "Build", "BANNER"]
