"""Format sniffing by content: each NGSIM/EPA layout detected, unknown and ambiguous input."""

from __future__ import annotations

from pathlib import Path

import pytest

from forensic.errors import IngestError
from ingest.registry import REGISTRY, Ingester, IngestOptions, detect_format, ingest_sources, load_all
from tests.ingest._paths import EPA_BROKEN, EPA_URBAN, NGSIM_BROKEN, NGSIM_CSV, NGSIM_TEXT


@pytest.mark.parametrize(("path", "fmt"), [
    (NGSIM_CSV, "ngsim"), (NGSIM_TEXT, "ngsim"), (NGSIM_BROKEN, "ngsim"),
    (EPA_URBAN, "epa"), (EPA_BROKEN, "epa"),
])
def test_samples_detected(path: Path, fmt: str) -> None:
    assert detect_format(path) == fmt


def test_detection_ignores_the_suffix(tmp_path: Path) -> None:
    for src, fmt in ((NGSIM_CSV, "ngsim"), (NGSIM_TEXT, "ngsim"), (EPA_URBAN, "epa")):
        renamed = tmp_path / f"evidence-{fmt}-{src.suffix.strip('.')}.bin"
        renamed.write_bytes(src.read_bytes())
        assert detect_format(renamed) == fmt


def test_csv_header_case_and_bom(tmp_path: Path) -> None:
    lines = NGSIM_CSV.read_text().splitlines()
    path = tmp_path / "t.csv"
    path.write_text("\ufeff" + lines[0].upper() + "\n" + "\n".join(lines[1:50]) + "\n")
    assert detect_format(path) == "ngsim"


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(("name", "data"), [
    ("empty.csv", b""),
    ("other.csv", b"a,b,c\n1,2,3\n"),
    ("ngsim-header-without-headway.csv",
     NGSIM_CSV.read_bytes().split(b"\n")[0].replace(b"Space_Headway", b"Gap") + b"\n1,2\n"),
    ("seventeen.txt", b" ".join([b"1"] * 17) + b"\n"),
    ("binary.bin", bytes(range(256)) * 8),
    ("prose.txt", b"Dear investigator,\nplease find the logs attached.\n"),
])
def test_unknown_input_lists_formats_tried(tmp_path: Path, name: str, data: bytes) -> None:
    path = _write(tmp_path, name, data)
    with pytest.raises(IngestError) as err:
        detect_format(path)
    msg = str(err.value)
    assert str(path) in msg and "unknown input format" in msg
    for fmt in load_all():
        assert fmt in msg


class _Everything(Ingester):
    name = "zz-everything"
    description = "test double that claims every input"

    def sniff(self, path: Path, head: bytes) -> bool:
        return True


def test_ambiguous_input_names_the_matches(monkeypatch: pytest.MonkeyPatch) -> None:
    load_all()
    monkeypatch.setitem(REGISTRY, "zz-everything", _Everything())
    with pytest.raises(IngestError, match=r"ambiguous input format, matches epa, zz-everything; pass `format`"):
        detect_format(EPA_URBAN)


def test_missing_and_mixed_inputs(tmp_path: Path) -> None:
    with pytest.raises(IngestError, match="no such file"):
        detect_format(tmp_path / "absent.csv")
    with pytest.raises(IngestError, match="several formats"):
        ingest_sources([NGSIM_CSV, EPA_URBAN])


def test_forced_wrong_format_is_an_ingest_error() -> None:
    with pytest.raises(IngestError, match="line 1: not NGSIM"):
        ingest_sources([EPA_URBAN], "ngsim", IngestOptions(vehicle="1"))
    with pytest.raises(IngestError, match="a drive needs at least 2"):
        ingest_sources([NGSIM_TEXT], "epa")
    with pytest.raises(IngestError, match="unknown `format` 'nope'"):
        ingest_sources([EPA_URBAN], "nope")
