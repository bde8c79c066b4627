"""Provenance records: hashes of inputs, tool version, deterministic JSON."""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

from forensic import __version__

TOOL_NAME = "forensic"


def sha256_file(path: str | os.PathLike[str], chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of a file, read (read-only) in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def input_record(
    path: str | os.PathLike[str],
    producer: str,
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A provenance entry for one input file: path, size, sha256, producer and options."""
    p = Path(path)
    return {
        "path": str(p),
        "size_bytes": p.stat().st_size,
        "sha256": sha256_file(p),
        "producer": producer,
        "producer_version": __version__,
        "options": dict(sorted((options or {}).items())),
    }


def _clean(value: Any) -> Any:
    """Make a value JSON-safe and deterministic (NaN/inf -> None, numpy -> Python)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _clean(value.tolist())
    if isinstance(value, float):
        if not math.isfinite(value):
            return None
        return value
    return value


def dumps_deterministic(data: Any, indent: int | None = 2) -> str:
    """JSON with sorted keys, NaN mapped to null and a trailing newline."""
    return json.dumps(_clean(data), sort_keys=True, indent=indent, allow_nan=False) + "\n"
