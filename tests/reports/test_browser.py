"""The HTML report in a real browser (Debian chromium, headless): it renders, it requests
nothing from the network, a script payload planted in a vehicle id does not run, and the
report printed to PDF carries the damaged evidence's warnings, its identity on every page,
the collapsed sections expanded, and internal links that resolve to their anchors."""

from __future__ import annotations

import http.server
import re
import shutil
import struct
import subprocess
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from forensic.provenance import sha256_file
from forensic.trace import read_trace, write_trace
from ingest.registry import IngestOptions, ingest_sources
from reports.html import render_report, write_text
from reports.incidents import build_incidents
from reports.sources import load_bundle
from tests.reports import pdf_text
from tests.reports.conftest import PAYLOAD, plant, replay_to

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
WINDOW = (1280, 2000)


class _Counter(http.server.BaseHTTPRequestHandler):
    hits: list[str] = []

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        type(self).hits.append(self.path)
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        return


@pytest.fixture
def beacon() -> Iterator[tuple[str, list[str]]]:
    """A local HTTP server counting requests: ``(url, hits)``."""
    _Counter.hits = []
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Counter)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/beacon", _Counter.hits
    finally:
        server.shutdown()
        server.server_close()


def chromium(page: Path, tmp: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    profile = tmp / f"profile-{len(list(tmp.glob('profile-*')))}"
    profile.mkdir()
    return subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *extra, page.as_uri()],
                          capture_output=True, text=True, timeout=120, check=False)


def png_stats(path: Path) -> tuple[int, int, float, int]:
    """Width, height, share of non-zero filtered bytes, distinct byte values (a sample)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, size = 8, b"", (0, 0)
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            size = struct.unpack(">II", body[:8])
        elif kind == b"IDAT":
            idat += body
    raw = zlib.decompress(idat)[::37]
    return size[0], size[1], sum(1 for b in raw if b) / len(raw), len(set(raw))


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not on PATH (Debian: apt-get install chromium)")
def test_report_renders_offline_and_payload_does_not_run(paper_runs: dict[str, Path], tmp_path: Path,
                                                         beacon: tuple[str, list[str]]) -> None:
    url, hits = beacon
    payload = PAYLOAD + f'<img src="{url}">'
    src = read_trace(paper_runs["paper-v2x-mixed"].with_suffix(".parquet"))
    trace = write_trace(plant(src, 6, payload), tmp_path / "payload.parquet")
    bundle = load_bundle(replay_to(trace, tmp_path / "payload.json"))
    page = write_text(render_report(bundle, build_incidents(bundle)), tmp_path / "report.html")

    shot = tmp_path / "shot.png"
    run = chromium(page, tmp_path, f"--screenshot={shot}", f"--window-size={WINDOW[0]},{WINDOW[1]}")
    assert shot.is_file(), run.stderr[-2000:]
    width, height, busy, distinct = png_stats(shot)
    assert (width, height) == WINDOW
    assert busy > 0.01 and distinct > 50  # a blank page: ~0.0003 and 3

    dom = chromium(page, tmp_path, "--dump-dom").stdout
    assert "<title>forensic incident report: scenario paper-v2x-mixed (simulated)</title>" in dom
    assert "PWNED" in dom  # shown as text
    assert "<img" not in dom and "<script" not in dom
    assert hits == []  # nothing was requested


BROKEN = Path(__file__).resolve().parents[2] / "samples" / "logs" / "broken"


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not on PATH (Debian: apt-get install chromium)")
def test_damaged_log_prints_its_warnings_identity_and_links(tmp_path: Path) -> None:
    sample = BROKEN / "corrupt-chunk.mcap"
    trace = write_trace(ingest_sources([sample], "auto", IngestOptions()), tmp_path / "trace.parquet")
    bundle = load_bundle(replay_to(trace, tmp_path / "findings.json"))
    doc = build_incidents(bundle)
    page = write_text(render_report(bundle, doc), tmp_path / "report.html")
    pdf = tmp_path / "report.pdf"
    run = chromium(page, tmp_path, "--no-pdf-header-footer", f"--print-to-pdf={pdf}")
    assert pdf.is_file(), run.stderr[-2000:]
    data = pdf.read_bytes()
    text = pdf_text.text(data)
    flat = pdf_text.squashed(text)
    # the warnings, their places and the messages they lost
    assert doc["integrity"]["warnings"]
    for w in doc["integrity"]["warnings"]:
        assert pdf_text.squashed(w["message"]) in flat and pdf_text.squashed(w["location"]) in flat
    assert pdf_text.squashed("Damaged evidence: 93.9 % of the recording could be read") in flat
    assert pdf_text.squashed("no attack detected in the part that could be read (93.9 % of the recording)") in flat
    # the identity, on every page (the @page header) and in the header block
    sha = sha256_file(sample)
    pages = len(re.findall(rb"/Type /Page\b", data))
    assert pages >= 2
    assert text.count(f"corrupt-chunk.mcap / sha256 {sha}") == pages
    assert pdf_text.squashed(str(sample)) in flat and "28926 B" in text and "forensic 0.1.0" in text
    # collapsed sections printed expanded: the rules of the log evidence (a closed <details>)
    assert "repeat_min_s" in text and "stop_interval_factor" in text
    # internal links resolve to named destinations (anchors) in the PDF, and in the page
    used, defined = pdf_text.links(data)
    assert "integrity" in used and set(used) <= defined
    html = page.read_text(encoding="utf-8")
    ids = set(re.findall(r'id="([^"]+)"', html))
    assert [h for h in re.findall(r'href="#([^"]+)"', html) if h not in ids] == []


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not on PATH (Debian: apt-get install chromium)")
def test_attacked_report_links_resolve_in_print(paper_runs: dict[str, Path], tmp_path: Path) -> None:
    bundle = load_bundle(paper_runs["paper-v2x-mixed"])
    page = write_text(render_report(bundle, build_incidents(bundle)), tmp_path / "report.html")
    pdf = tmp_path / "report.pdf"
    chromium(page, tmp_path, "--no-pdf-header-footer", f"--print-to-pdf={pdf}")
    used, defined = pdf_text.links(pdf.read_bytes())
    # verdict rows -> timelines, events -> figures and their attack-window copies
    assert {"vehicle-6", "fig-r_c", "fig-r_c-zoom", "fig-psi"} <= set(used)
    assert set(used) <= defined
