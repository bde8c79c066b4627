"""The ingester registry: every module of the family registers, found by walking the package."""

from __future__ import annotations

import ast
from pathlib import Path

from ingest.registry import INGESTER_MODULES, REGISTRY, Ingester, load_all

PACKAGE = Path(__file__).resolve().parents[2] / "ingest"


def _defines_an_ingester(path: Path) -> list[str]:
    """Names of the classes of a module that subclass ``Ingester``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [node.name for node in ast.walk(tree) if isinstance(node, ast.ClassDef)
            and any((isinstance(b, ast.Name) and b.id == "Ingester") or (isinstance(b, ast.Attribute) and
                                                                          b.attr == "Ingester") for b in node.bases)]


def test_every_module_defining_an_ingester_is_listed_and_registers() -> None:
    defining = {f"ingest.{p.stem}": _defines_an_ingester(p) for p in sorted(PACKAGE.rglob("*.py"))
                if p.stem != "registry" and _defines_an_ingester(p)}
    assert defining, "no ingester found"
    assert set(defining) == set(INGESTER_MODULES)
    registry = load_all()
    by_module: dict[str, set[str]] = {}
    for name, ingester in registry.items():
        assert isinstance(ingester, Ingester) and ingester.name == name
        by_module.setdefault(type(ingester).__module__, set()).add(type(ingester).__name__)
    for module, classes in defining.items():
        assert set(classes) <= by_module.get(module, set()), module
    assert len(set(registry)) == len(REGISTRY)
