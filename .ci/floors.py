"""Print pip constraints that pin every dependency of pyproject.toml to its floor (>=X as ==X).

CI installs the project with them in a second venv and runs the tests there, so a floor that
the code outgrew fails CI instead of a user's install. Every dependency must have a floor.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[[^\]]*\])?\s*(.*)$")


def floors(pyproject: Path) -> dict[str, str]:
    """{name: floor version} of the dependencies and every optional extra."""
    project = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]
    reqs = list(project.get("dependencies", []))
    for extra in project.get("optional-dependencies", {}).values():
        reqs += extra
    out = {}
    for req in reqs:
        name, spec = _REQ.match(req.split(";")[0]).groups()
        low = re.search(r">=\s*([0-9][^,\s]*)", spec)
        if low is None:
            raise SystemExit(f"{pyproject}: {req!r} has no floor (>=)")
        out[name.lower()] = low.group(1)
    return out


if __name__ == "__main__":
    root = Path(__file__).resolve().parent.parent
    for name, version in floors(root / "pyproject.toml").items():
        print(f"{name}=={version}")
    sys.exit(0)
