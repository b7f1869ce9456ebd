"""The house's shape stays as docs/layout.md draws it: no class over 250 lines, and the
simulator imported only by itself, the pipelines that build synthetic worlds and the CLI."""

from __future__ import annotations

import ast
from pathlib import Path

import perloc

ROOT = Path(perloc.__file__).parent
MAX_CLASS_LINES = 250
# who may import perloc.sim: the product (collect, features, learn, localize, app) may not
SIM_USERS = ("sim", "cli", "pipeline/benchmark.py", "pipeline/demo.py", "pipeline/scale.py")


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        yield path.relative_to(ROOT).as_posix(), ast.parse(path.read_text())


def test_no_class_is_over_250_lines():
    big = [f"{name}: {node.name} {node.end_lineno - node.lineno + 1} lines"
           for name, tree in _modules() for node in ast.walk(tree)
           if isinstance(node, ast.ClassDef)
           and node.end_lineno - node.lineno + 1 > MAX_CLASS_LINES]
    assert not big, big


def _imports(tree: ast.AST) -> set[str]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_the_product_does_not_import_the_simulator():
    wrong = [name for name, tree in _modules()
             if not name.startswith(SIM_USERS)
             and any(m == "perloc.sim" or m.startswith("perloc.sim.") for m in _imports(tree))]
    assert not wrong, wrong
