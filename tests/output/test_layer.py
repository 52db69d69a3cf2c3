"""The output layer sits above the core: models, geometry, fitting and animation import
neither :mod:`facefit.output` nor :mod:`facefit.render` (nor the CLI or batch above them),
not even inside a function, so fitting needs neither matplotlib, pillow nor plotly."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import facefit

PACKAGE = Path(facefit.__file__).parent
CORE = ("models", "geometry", "fitting", "animation")
ABOVE = ("facefit.output", "facefit.render", "facefit.cli", "facefit.batch")


def imported_modules(path: Path) -> set[str]:
    """Every ``facefit`` module named by an import anywhere in ``path`` (functions included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return {n for n in names if n.startswith("facefit")}


def test_the_core_imports_nothing_of_the_layers_above():
    files = [p for part in CORE for p in (PACKAGE / part).rglob("*.py")]
    assert len(files) > 30
    leaks = {str(p.relative_to(PACKAGE)): sorted(n for n in imported_modules(p)
                                                 if n.startswith(ABOVE))
             for p in files}
    leaks = {k: v for k, v in leaks.items() if v}
    assert not leaks, f"core modules importing output/render/cli/batch: {leaks}"
    # the check sees imports inside functions: the writers above do import the core
    assert "facefit.fitting.tracking" in imported_modules(PACKAGE / "output" / "tracking.py")


def test_fitting_loads_without_the_picture_libraries():
    code = ("import sys, facefit.fitting.personalize, facefit.fitting.tracking, "
            "facefit.fitting.video, facefit.animation\n"
            "print(sorted(m for m in ('matplotlib', 'PIL', 'plotly', 'facefit.render', "
            "'facefit.output') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True, timeout=120)
    assert result.stdout.strip() == "[]"
