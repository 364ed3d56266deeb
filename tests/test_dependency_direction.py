"""The packages meet only where the design says: ecu and plant depend on dbc, never on each other
or on tools; dbc depends on neither. Checked on the source (every import statement, including
the ones inside functions), so a late import cannot hide a leak."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"dbc": {"ecu", "plant", "tools"}, "ecu": {"plant", "tools"}, "plant": {"ecu", "tools"}}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update((alias.name.split(".")[0], node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module.split(".")[0], node.lineno))
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_what_the_dependency_direction_allows(package):
    leaks = [f"{path.relative_to(ROOT)}:{line} imports {name}"
             for path in sorted((ROOT / package).rglob("*.py"))
             for name, line in sorted(imported_packages(path)) if name in FORBIDDEN[package]]
    assert not leaks, "\n".join(leaks)


def test_the_checker_sees_imports_inside_functions(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from tools.kpi import rms\n    import plant.vehicle\n")
    assert {name for name, _ in imported_packages(src)} == {"tools", "plant"}
