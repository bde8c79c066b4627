"""The NGSIM and EPA samples are what samples/generate.py writes, byte for byte, and small."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from tests.ingest._paths import SAMPLES


def _generator():
    spec = importlib.util.spec_from_file_location("samples_generate", SAMPLES / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[spec.name]
    return module


@pytest.mark.parametrize("family", ["generate_ngsim", "generate_epa"])
def test_samples_regenerate_identically(tmp_path: Path, family: str) -> None:
    gen = _generator()
    assert getattr(gen, family) in gen.FAMILIES
    written = getattr(gen, family)(tmp_path)
    assert written
    for path in written:
        committed = SAMPLES / path.relative_to(tmp_path)
        assert committed.read_bytes() == path.read_bytes(), f"{committed} differs from generate.py's output"
    total = sum(p.stat().st_size for p in written)
    assert total < 400_000, total


def test_epa_sample_is_crlf_without_final_newline() -> None:
    raw = (SAMPLES / "epa" / "synurb.txt").read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n") and not raw.endswith(b"\n")
