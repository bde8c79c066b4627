"""Property: damaged input never crashes the NGSIM and EPA ingesters with anything but a
project error (random bytes, truncated samples, flipped bytes)."""

from __future__ import annotations

import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from forensic.errors import ForensicError
from forensic.trace import Trace, conform, validate_frame
from ingest.epa import EpaIngester
from ingest.ngsim import NgsimIngester
from ingest.registry import IngestOptions
from tests.ingest._paths import EPA_BROKEN, EPA_URBAN, NGSIM_BROKEN, NGSIM_TEXT

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NGSIM_OPTIONS = (IngestOptions(vehicle="201"), IngestOptions(platoon="201"), IngestOptions(),
                 IngestOptions(vehicle="101"))
SAMPLES = {p.name: p.read_bytes() for p in (NGSIM_BROKEN, NGSIM_TEXT, EPA_URBAN, EPA_BROKEN)}


def _survives(data: bytes, ingester: object, options: IngestOptions) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "input"
        path.write_bytes(data)
        try:
            trace = ingester.ingest([path], options)  # type: ignore[attr-defined]
        except ForensicError:
            return
        assert isinstance(trace, Trace)
        rows = trace.meta["provenance"][0]["rows"]
        assert rows["read"] == rows["kept"] + sum(rows["rejected"].values())
        validate_frame(conform(trace.frame), str(path))


@SETTINGS
@given(data=st.binary(max_size=4096), which=st.integers(0, len(NGSIM_OPTIONS) - 1))
def test_random_bytes_ngsim(data: bytes, which: int) -> None:
    _survives(data, NgsimIngester(), NGSIM_OPTIONS[which])


@SETTINGS
@given(data=st.binary(max_size=4096))
def test_random_bytes_epa(data: bytes) -> None:
    _survives(data, EpaIngester(), IngestOptions())


@SETTINGS
@given(name=st.sampled_from(sorted(SAMPLES)), cut=st.floats(0.0, 1.0), which=st.integers(0, 3),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=3))
def test_truncated_and_flipped_samples(name: str, cut: float, which: int,
                                       flips: list[tuple[float, int]]) -> None:
    data = bytearray(SAMPLES[name])
    for where, value in flips:
        data[int(where * (len(data) - 1))] = value
    data = bytes(data[: int(cut * len(data))])
    ingester = EpaIngester() if name.endswith(".txt") and "trajectories" not in name else NgsimIngester()
    options = IngestOptions() if isinstance(ingester, EpaIngester) else NGSIM_OPTIONS[which]
    _survives(data, ingester, options)


@SETTINGS
@given(lines=st.lists(st.text(alphabet="0123456789.,-\"NaN e\t", max_size=60), max_size=30))
def test_ngsim_like_lines(lines: list[str]) -> None:
    header = SAMPLES[NGSIM_BROKEN.name].split(b"\n")[0].decode()
    _survives(("\n".join([header, *lines]) + "\n").encode(), NgsimIngester(), IngestOptions(vehicle="1"))
