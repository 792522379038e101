"""The host: serial drivers, kinematics, sweep plans, run engine, datasets, CLI."""

import logging
from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("droplet-rig")
except _metadata.PackageNotFoundError:      # run from a source tree that was never installed
    __version__ = "0+unknown"

logging.getLogger(__name__).addHandler(logging.NullHandler())

from rig.runstore import load_run  # noqa: E402
from rig.catalog import catalog  # noqa: E402

__all__ = ["__version__", "catalog", "load_run"]
