"""The HTML report in a real browser (Debian chromium, headless): it renders, it requests
nothing from the network, and a script payload planted in a vehicle id does not run."""

from __future__ import annotations

import http.server
import shutil
import struct
import subprocess
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from forensic.trace import read_trace, write_trace
from reports.html import render_report, write_text
from reports.incidents import build_incidents
from reports.sources import load_bundle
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
    assert "<title>forensic incident report: payload.parquet</title>" in dom
    assert "PWNED" in dom  # shown as text
    assert "<img" not in dom and "<script" not in dom
    assert hits == []  # nothing was requested
