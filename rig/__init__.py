"""The host: serial drivers, kinematics, sweep plans, run engine, datasets, CLI."""

from rig.runstore import load_run

__all__ = ["load_run"]
