"""Paths of the samples and of the shared real data used by the ingest tests."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SAMPLES = REPO / "samples"
NGSIM_CSV = SAMPLES / "ngsim" / "trajectories-excerpt.csv"
NGSIM_TEXT = SAMPLES / "ngsim" / "trajectories-excerpt.txt"
NGSIM_BROKEN = SAMPLES / "ngsim" / "broken.csv"
EPA_URBAN = SAMPLES / "epa" / "synurb.txt"
EPA_BROKEN = SAMPLES / "epa" / "broken.txt"
#: Real files beside the project (``../shared/data``); absent in a fresh clone.
SHARED_DATA = REPO.parent / "shared" / "data"


def shared(relative: str) -> Path:
    """A real file under ``../shared/data``, or skip the test naming the missing path."""
    path = SHARED_DATA / relative
    if not path.is_file():
        pytest.skip(f"real data file {path} absent")
    return path
