"""``python -m firmware_sim``: see firmware_sim.server."""

import sys

from .server import main

if __name__ == "__main__":
    sys.exit(main())
