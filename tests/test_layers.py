"""The runtime's layers import downward only: ``runs/`` (dataset runs) sits above the pipeline
and its stages, and the outputs (the files of a scan) do not import the scoring that reads them."""

from __future__ import annotations

import ast
from pathlib import Path

RUNTIME = Path(__file__).resolve().parents[1] / "runtime"


def _imports(path: Path) -> set[str]:
    """The runtime modules ``path`` imports, as paths relative to ``runtime/`` (``runs/scans``)."""
    rel = path.relative_to(RUNTIME)
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = list(rel.parent.parts)[: len(rel.parent.parts) - (node.level - 1)]
            out.add("/".join(base + (node.module.split(".") if node.module else [])))
    return out


def _layer(path: Path) -> str:
    rel = path.relative_to(RUNTIME)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_nothing_below_runs_imports_runs():
    upward = {str(p.relative_to(RUNTIME)): sorted(m for m in _imports(p) if m.split("/")[0] == "runs")
              for p in RUNTIME.rglob("*.py") if _layer(p) not in ("runs", "__init__")}
    assert {k: v for k, v in upward.items() if v} == {}


def test_outputs_do_not_import_scoring():
    assert not [m for m in _imports(RUNTIME / "outputs.py") if m.split("/")[0] == "scoring"]
