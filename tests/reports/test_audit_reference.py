"""Reference drives (NGSIM tables, EPA cycles) found in folders are skipped, not failed."""

from __future__ import annotations

import shutil
from pathlib import Path

from forensic.app.discover import discover

SAMPLES = Path(__file__).resolve().parents[2] / "samples"


def test_reference_drives_in_folders_are_skipped_with_a_reason(tmp_path: Path) -> None:
    shutil.copy(SAMPLES / "epa" / "synurb.txt", tmp_path / "cycle.txt")
    shutil.copy(SAMPLES / "ngsim" / "trajectories-excerpt.csv", tmp_path / "ngsim.csv")
    shutil.copy(SAMPLES / "logs" / "paper-v2i-fdi.mcap", tmp_path / "log.mcap")
    candidates, skipped = discover([tmp_path], tmp_path / "out")
    assert [c.rel for c in candidates] == ["log.mcap"]
    reasons = {Path(s.path).name: s.reason for s in skipped}
    assert set(reasons) == {"cycle.txt", "ngsim.csv"}
    assert reasons["cycle.txt"].startswith("reference drive (epa)")
    assert reasons["ngsim.csv"].startswith("reference drive (ngsim)")


def test_a_reference_drive_named_explicitly_is_still_a_candidate(tmp_path: Path) -> None:
    path = tmp_path / "cycle.txt"
    shutil.copy(SAMPLES / "epa" / "synurb.txt", path)
    candidates, skipped = discover([path], tmp_path / "out")
    assert [c.kind for c in candidates] == ["log"] and skipped == []
