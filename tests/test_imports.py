"""Imports stand at the top of perloc's modules, except those whose measured cost a
process would pay without using them (the table of docs/layout.md): a new import inside a
function that is not one of them fails here."""

from __future__ import annotations

import ast
from pathlib import Path

import perloc

ROOT = Path(perloc.__file__).parent
# the measured exceptions of docs/layout.md ("Imports"), and the CLI's command modules
LAZY = ("sklearn", "scipy.stats", "scipy.io", "scipy.spatial", "dask.distributed",
        "dask.config",
        "matplotlib", "fastapi", "perloc.evaluate.figures", "perloc.evaluate.answers",
        "perloc.evaluate.benchmark_figures", "perloc.evaluate.localization",
        "perloc.evaluate.report")


def _lazy(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in LAZY)


def function_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of each import inside a function of the module at ``path``."""
    found = []
    for fn in ast.walk(ast.parse(path.read_text())):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    found += [(node.lineno, a.name) for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return found


def test_imports_inside_functions_are_only_the_measured_exceptions():
    wrong = [f"{path.relative_to(ROOT.parent)}:{line} {name}"
             for path in sorted(ROOT.rglob("*.py")) if "cli" not in path.parts
             for line, name in function_imports(path) if not _lazy(name)]
    assert not wrong, "imports to move to the top (or to measure, docs/layout.md):\n" + \
        "\n".join(wrong)


def test_the_check_sees_an_import_inside_a_function(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import json\n\ndef f():\n    import csv\n    from sklearn import svm\n")
    assert [n for _, n in function_imports(module) if not _lazy(n)] == ["csv"]
