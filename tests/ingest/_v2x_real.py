"""Helpers of the real-format V2X tests: the sample generator's modules, importable."""

from __future__ import annotations

import sys
from pathlib import Path

from tests.ingest._paths import SAMPLES

if str(SAMPLES) not in sys.path:
    sys.path.insert(0, str(SAMPLES))

import generate_v2x as gen  # noqa: E402
import v2x_drive as drive  # noqa: E402
import v2x_encode as enc  # noqa: E402

V2X = SAMPLES / "v2x"

__all__ = ["V2X", "drive", "enc", "gen", "Path"]
