"""Every document the code cites lives in the repository: each ``docs/...`` file named in a
docstring or comment exists, and nothing points outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCES = ["runtime", "diffssc", "export", "commands", "tests", "scripts"]
OUTSIDE = re.compile(r"DESIGN\.md|STYLE\.md|paper/diffssc\.tex|\.\./shared/")


def _files() -> list[Path]:
    out = [p for d in SOURCES for p in (REPO / d).rglob("*") if p.suffix in (".py", ".sh") and p.is_file()]
    return out + [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def test_every_cited_doc_exists() -> None:
    missing = []
    for path in _files():
        for name in re.findall(r"docs/[A-Za-z0-9_./-]+\.(?:md|png)", path.read_text(errors="replace")):
            if not (REPO / name).is_file():
                missing.append(f"{path.relative_to(REPO)}: {name}")
    assert not missing, missing


def test_nothing_cites_files_outside_the_repository() -> None:
    hits = [f"{p.relative_to(REPO)}:{i}" for p in _files() if p.name != "test_docs.py"
            for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1) if OUTSIDE.search(line)]
    assert not hits, hits
