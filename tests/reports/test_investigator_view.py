"""The investigator's view (issue 14): damaged evidence in front, the evidence's identity,
navigation, print layout, a palette without shared colours, the residual Parquet's schema."""

from __future__ import annotations

import html as htmllib
import io
import itertools
import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from rich.console import Console

from forensic.integrity import input_integrity, trace_integrity
from forensic.provenance import sha256_file
from forensic.trace import write_trace
from ingest.registry import IngestOptions, ingest_sources
from reports.html import css_string, print_css, render_report
from reports.incidents import build_incidents
from reports.sources import load_bundle
from reports.svg import PALETTE, line_style
from reports.terminal import print_report
from tests.reports.conftest import replay_to

ROOT = Path(__file__).resolve().parents[2]
BROKEN = ROOT / "samples" / "logs" / "broken"


def _audit_like(sample: Path, tmp: Path) -> Path:
    """Ingest a sample log as the audit does, replay it; the findings path."""
    trace = write_trace(ingest_sources([sample], "auto", IngestOptions()), tmp / "trace.parquet")
    return replay_to(trace, tmp / "findings.json")


@pytest.fixture(scope="module")
def damaged(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for name in ("corrupt-chunk.mcap", "truncated.mcap"):
        folder = tmp_path_factory.mktemp(name.replace(".", "-"))
        out[name] = _audit_like(BROKEN / name, folder)
    return out


def _doc(findings: Path) -> tuple[dict, str]:
    bundle = load_bundle(findings)
    doc = build_incidents(bundle, generated_at="2026-01-01T00:00:00Z")
    return doc, render_report(bundle, doc)


def test_damaged_logs_are_worded_for_the_part_that_could_be_read(damaged: dict[str, Path]) -> None:
    cc, _ = _doc(damaged["corrupt-chunk.mcap"])
    integ = cc["integrity"]
    # 234 messages read, 15 lost to the bad chunk: 234 / 249 = 93.98 %, floored to 93.9 %
    assert (integ["status"], integ["messages_lost"], integ["readable_percent"]) == ("damaged", 15, 93.9)
    assert cc["summary"]["verdict_text"] == "no attack detected in the part that could be read (93.9 % of the recording)"
    assert cc["summary"]["headline"].startswith("No attack detected in the part that could be read (93.9 %")
    assert [w["messages_lost"] for w in integ["warnings"]] == [15, 0]
    tr, _ = _doc(damaged["truncated.mcap"])
    # the file ends inside a record at byte 9595 of 9642: 47 bytes unread
    assert (tr["integrity"]["unread_bytes"], tr["integrity"]["truncated"]) == (47, True)
    assert tr["integrity"]["readable_percent"] == 99.5
    assert "(99.5 % of the recording)" in tr["summary"]["verdict_text"]


def test_banner_lists_every_warning_with_place_and_losses(damaged: dict[str, Path]) -> None:
    for findings in damaged.values():
        doc, page = _doc(findings)
        banner = re.search(r'<section id="integrity" class="banner">(.*?)</section>', page, re.S)
        assert banner, "no integrity banner"
        assert page.index('id="integrity"') < page.index('id="summary"')  # in front
        text = htmllib.unescape(banner.group(1))
        for w in doc["integrity"]["warnings"]:
            assert w["message"] in text and f"{w['source']}: {w['location']}" in text
            assert f'<td class="num">{w["messages_lost"]}</td>' in banner.group(1)
        assert f"{doc['integrity']['readable_percent']:.1f} % of the recording could be read" in text
        assert '<p class="headline damaged">No attack detected in the part that could be read' in page  # amber


def test_terminal_report_has_identity_and_banner(damaged: dict[str, Path]) -> None:
    doc, _ = _doc(damaged["corrupt-chunk.mcap"])
    buf = io.StringIO()
    print_report(doc, Console(file=buf, width=400, color_system=None))
    out = buf.getvalue()
    sha = sha256_file(BROKEN / "corrupt-chunk.mcap")
    assert f"evidence: {BROKEN / 'corrupt-chunk.mcap'} (ingest.mcap, 28926 B, sha256 {sha})" in out
    assert "DAMAGED EVIDENCE: 93.9 % of the recording could be read; 15 message(s) lost" in out
    assert "byte 2002, chunk 1: chunk skipped" in out and "(messages lost: 15)" in out
    assert out.index("DAMAGED EVIDENCE") < out.index("No attack detected in the part that could be read")


def test_intact_trace_has_no_banner(paper_runs: dict[str, Path]) -> None:
    doc, page = _doc(paper_runs["paper-v2x-mixed"])
    assert doc["integrity"]["status"] == "intact" and doc["integrity"]["readable_percent"] == 100.0
    assert 'id="integrity"' not in page
    assert doc["summary"]["headline"].startswith("The platoon was attacked")


def test_integrity_counts_damaged_rows_not_duplicates() -> None:
    rec = {"path": "a.csv", "rows": {"read": 100, "kept": 90, "rejected": {"nan": 4, "duplicate": 6}},
           "size_bytes": 1000}
    got = input_integrity(rec, [])
    assert (got["rows_damaged"], got["readable_percent"], got["damaged"]) == (4, 96.0, True)
    skipped = {"source": "a.mcap", "location": "byte 100", "message": "x; skipped to the next intact chunk at byte 300"}
    got = trace_integrity([{"path": "a.mcap", "rows": {"read": 10, "kept": 10, "rejected": {}}, "size_bytes": 1000}],
                          [skipped])
    assert (got["unread_bytes"], got["readable_percent"], got["status"]) == (200, 80.0, "damaged")


def test_identity_names_the_original_log(damaged: dict[str, Path]) -> None:
    doc, page = _doc(damaged["corrupt-chunk.mcap"])
    sha = sha256_file(BROKEN / "corrupt-chunk.mcap")
    assert "<title>forensic incident report: corrupt-chunk.mcap</title>" in page
    assert "<h1>Incident report: corrupt-chunk.mcap</h1>" in page
    assert "trace.parquet</h1>" not in page
    head = page[page.index("<header"):page.index("</header>")]
    for text in (str(BROKEN / "corrupt-chunk.mcap"), sha, "28926 B", "0.200 s to 3.000 s", "forensic 0.1.0"):
        assert text in head
    ident = doc["identity"]
    assert ident["logs"][0]["sha256"] == sha and ident["logs"][0]["size_bytes"] == 28926
    # and on every printed page: the @page header carries the label and the sha256
    assert f"@top-left{{content:{css_string('corrupt-chunk.mcap / sha256 ' + sha)}" in page


def test_print_layout(paper_runs: dict[str, Path]) -> None:
    _, page = _doc(paper_runs["paper-v2x-mixed"])
    sheet = re.findall(r"<style>(.*?)</style>", page, re.S)[0]
    printed = re.search(r"@media print\{(.*)\}", sheet).group(1)
    assert "details::details-content{content-visibility:visible;display:block}" in printed  # sections expanded
    assert "pre{max-height:none;overflow:visible" in printed  # no scroll boxes
    assert "table.keep,figure" in printed and "break-inside:avoid" in printed  # tables not split
    assert '<table class="keep verdicts">' in page


def test_css_string_cannot_escape_the_rule() -> None:
    nasty = 'x"}body{display:none}@import "http://e/";\\'
    lit = css_string(nasty)
    assert lit.startswith('"') and lit.endswith('"') and '"' not in lit[1:-1]
    assert "{" not in lit and "}" not in lit and "\\000022 " in lit
    assert "http://" not in print_css({"label": nasty, "logs": [], "tool_version": "0"})


def _anchors(page: str) -> tuple[list[str], set[str]]:
    return re.findall(r'href="#([^"]+)"', page), set(re.findall(r'id="([^"]+)"', page))


def test_navigation_links_resolve(paper_runs: dict[str, Path]) -> None:
    doc, page = _doc(paper_runs["paper-v2x-mixed"])
    hrefs, ids = _anchors(page)
    assert hrefs and not [h for h in hrefs if h not in ids]
    for i in doc["summary"]["attacked_vehicles"]:  # verdict rows link to the timelines
        assert f'<a href="#vehicle-{i}">{i}</a>' in page
    rows = re.findall(r'<tr id="ev-6-\d+">(.*?)</tr>', page)
    det = next(r for r in rows if "V2X attack detected" in r)
    assert '<a href="#fig-r_c">V2X attack detected</a> (<a href="#fig-r_c-zoom">zoom</a>)' in det
    iso = next(r for r in rows if "V2I attack isolated" in r)
    assert '<a href="#fig-psi">' in iso


def test_plots_mark_every_excursion_and_the_earliest_evidence(paper_runs: dict[str, Path]) -> None:
    doc, page = _doc(paper_runs["paper-v2x-mixed"])
    n_v2x = sum(1 for v in doc["vehicles"] for e in v["events"] if e["kind"] in ("v2x_detection", "v2x_excursion"))
    fig = re.search(r'<figure id="fig-r_c">(.*?)</figure>', page, re.S).group(1)
    assert n_v2x > 3 and fig.count('fill-opacity="0.55"') == n_v2x
    attacked = doc["summary"]["attacked_vehicles"]
    assert fig.count('stroke-dasharray="8 3 2 3"') == len(attacked)  # earliest log evidence per vehicle
    assert "5: log 25.00 s" in fig
    zoom = re.search(r'<figure id="fig-velocity-zoom">(.*?)</figure>', page, re.S).group(1)
    window = re.search(r"Attack window ([\d.]+) s to ([\d.]+) s", zoom)
    assert window and 20.0 < float(window.group(1)) < 25.0


def _lab(hex_colour: str) -> np.ndarray:
    c = np.array([int(hex_colour[k:k + 2], 16) for k in (1, 3, 5)], dtype=float) / 255
    c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]) @ c
    f = np.cbrt(xyz / np.array([0.95047, 1.0, 1.08883]))
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def test_no_two_vehicles_share_a_colour() -> None:
    assert len(PALETTE) == 24
    gaps = [float(np.linalg.norm(_lab(a) - _lab(b))) for a, b in itertools.combinations(PALETTE, 2)]
    assert min(gaps) > 30  # CIE76; the old palette had #0072b2 / #56b4e9 (vehicles 0 and 5)
    assert len({line_style(i) for i in range(96)}) == 96


def test_residual_parquet_schema(paper_runs: dict[str, Path]) -> None:
    findings = paper_runs["paper-v2x-mixed"]
    path = findings.with_name(findings.stem + ".residuals.parquet")
    f = pq.ParquetFile(path)
    schema = f.schema_arrow
    for name in ("t_ns", "t_s", "vehicle", "vehicle_id", "v2x_flag", "v2i_flag", "mode_ref", "valid"):
        assert not schema.field(name).nullable, name
    for name in ("r_m", "r_c", "psi_m"):
        assert schema.field(name).nullable
    cols = [schema.names[s.column_index] for s in f.metadata.row_group(0).sorting_columns]
    assert cols == ["vehicle", "t_ns"]
    meta = json.loads(schema.metadata[b"forensic.residuals"])
    trace = findings.with_suffix(".parquet")
    assert meta["inputs"] == [{"path": str(trace), "role": "trace", "sha256": sha256_file(trace),
                               "size_bytes": trace.stat().st_size}]
    table = f.read(columns=["vehicle", "vehicle_id"]).to_pylist()
    assert {(r["vehicle"], r["vehicle_id"]) for r in table} == {(i, f"cav-{i:02d}") for i in range(1, 12)}
