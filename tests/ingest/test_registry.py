"""The ingester registry: every module of the family registers, found by walking the package."""

from __future__ import annotations

import ast
from pathlib import Path

from ingest.registry import INGESTER_MODULES, REGISTRY, Ingester, IngestOptions, load_all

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


def _project_inputs(tmp: Path) -> dict[str, tuple[Path, IngestOptions]]:
    """One input per format that the project commits or builds (never ``../shared``)."""
    from tests.ingest._paths import EPA_URBAN, NGSIM_CSV, SAMPLES
    from tests.ingest.test_ngsim_mat_written import cells, write_mat
    from tests.ingest.test_openacc_excerpt import excerpt_lines

    openacc = tmp / "openacc.csv"
    openacc.write_text("\n".join(excerpt_lines()) + "\n", encoding="utf-8")
    logs, v2x = SAMPLES / "logs", SAMPLES / "v2x"
    return {
        "ngsim": (NGSIM_CSV, IngestOptions(vehicle="130")),
        "epa": (EPA_URBAN, IngestOptions()),
        "mcap": (logs / "nominal-highway.mcap", IngestOptions()),
        "ros1bag": (logs / "nominal-highway.bag", IngestOptions()),
        "ros2bag": (logs / "nominal-highway.ros2", IngestOptions()),
        "ngsim-mat": (write_mat(tmp / "lane.mat", cells()), IngestOptions()),
        "openacc": (openacc, IngestOptions()),
        "carma": (v2x / "carma-ros1-accel-fdi", IngestOptions()),
        "etsi-cam": (v2x / "etsi-cam-replay", IngestOptions()),
        "j2735-json": (v2x / "j2735-json-inject", IngestOptions()),
    }


def test_every_ingester_reads_an_input_of_the_project(tmp_path: Path) -> None:
    """A fresh clone (without ``../shared``) exercises every registered ingester: each reads a
    committed sample or a file the tests write, found by content as its own format."""
    from ingest.registry import detect_format, ingest_sources

    inputs = _project_inputs(tmp_path)
    assert set(inputs) == set(load_all()), "an ingester without a stand-alone input"
    for fmt, (path, options) in inputs.items():
        assert "shared" not in path.parts, path
        assert detect_format(path) == fmt, path
        trace = ingest_sources([path], fmt, options)
        assert trace.frame.height > 0 and trace.n_vehicles >= 1, fmt
