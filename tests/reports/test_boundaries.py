"""Import directions: ingest and the core never import the reporter."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def test_reports_is_imported_only_by_the_cli() -> None:
    offenders = []
    for package in ("ingest", "forensic"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.is_relative_to(ROOT / "forensic" / "cli"):
                continue
            bad = sorted(m for m in imported_modules(path) if m == "reports" or m.startswith("reports."))
            if bad:
                offenders.append(f"{path.relative_to(ROOT)}: {bad}")
    assert offenders == []


def test_reports_never_imports_the_cli() -> None:
    for path in sorted((ROOT / "reports").rglob("*.py")):
        assert not [m for m in imported_modules(path) if m.startswith("forensic.cli")], path
