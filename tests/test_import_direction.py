"""The packages import one way (docs/architecture.md, "the direction of imports"): every
import of every module, at the top or inside a function, is checked against that table."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: package -> the packages of ours it may import
ALLOWED = {
    "droplet_firmware": set(),
    "firmware_sim": {"droplet_firmware"},
    "analysis": {"droplet_firmware"},
    "calibration": {"analysis", "droplet_firmware"},
    "rig": {"analysis", "droplet_firmware"},
    "lab": {"rig", "calibration", "analysis", "firmware_sim", "droplet_firmware"},
}


def imported_packages(path: Path) -> set[str]:
    """The top-level names `path` imports (absolute imports only; relative ones stay inside)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_package_imports_only_what_the_table_allows(package):
    ours = set(ALLOWED)
    wrong = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = (imported_packages(path) & ours) - ALLOWED[package] - {package}
        if bad:
            wrong[str(path.relative_to(ROOT))] = sorted(bad)
    assert not wrong, f"{package} may import only {sorted(ALLOWED[package])}: {wrong}"


def test_the_checker_sees_an_import_inside_a_function(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from analysis.models import ModelSet\n    import rig.link\n")
    assert imported_packages(f) == {"analysis", "rig"}
