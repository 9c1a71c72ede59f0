"""The packages import one way (docs/design.md, "Where the code is"): a change that makes a lower
layer import a higher one fails here, naming the file and the import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "datatools": set(),
    "labels": {"datatools"},
    "shards": {"datatools"},
    "model": {"datatools", "shards"},
    "cli": {"datatools", "labels", "shards", "model"},
}


def _imports(path: Path) -> set[str]:
    """The project packages a file imports (absolute imports, also inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found.update(n.split(".")[0] for n in names if n.split(".")[0] in ALLOWED)
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_package_imports_only_the_layers_below_it(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, package
    wrong = [f"{f.relative_to(ROOT)} imports {other}" for f in files
             for other in sorted(_imports(f) - ALLOWED[package] - {package})]
    assert not wrong, wrong


def test_the_check_sees_imports_inside_functions(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import numpy\nfrom labels.build import build_occ\n\ndef g():\n    import model.nn\n")
    assert _imports(f) == {"labels", "model"}
