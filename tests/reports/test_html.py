"""The HTML report: self-contained, small, escaped, deterministic."""

from __future__ import annotations

import base64
import hashlib
import re
from html.parser import HTMLParser
from pathlib import Path

from reports.html import render_report
from reports.incidents import build_incidents
from reports.sources import load_bundle

EXTERNAL = re.compile(r"""(?:src|href|action|data|poster)\s*=\s*["']?\s*(?:https?:|//|ftp:|file:)""", re.I)


def render(findings: Path, generated_at: str = "2026-01-01T00:00:00Z") -> str:
    bundle = load_bundle(findings)
    return render_report(bundle, build_incidents(bundle, generated_at=generated_at))


def test_self_contained_and_small(paper_runs: dict[str, Path]) -> None:
    for findings in paper_runs.values():
        html = render(findings)
        assert not EXTERNAL.search(html)
        assert "<script" not in html.lower() and "<link" not in html.lower() and "<iframe" not in html.lower()
        assert not re.search(r"url\((?!#)", html) and "@import" not in html  # url(#clip) is local
        m = re.search(r'<meta http-equiv="Content-Security-Policy" content="([^"]+)">', html)
        assert m and m.group(1).startswith("default-src 'none'; style-src 'sha256-")
        styles = re.findall(r"<style>(.*?)</style>", html, re.S)
        assert len(styles) == 2  # the style sheet and the printed page header
        for css in styles:
            digest = base64.b64encode(hashlib.sha256(css.encode()).digest()).decode()
            assert f"'sha256-{digest}'" in m.group(1)
        assert len(html.encode()) < 400_000
        # legend + velocity, position, r_c, |psi|, and the same over the attack window
        assert html.count("<svg") == 9
        for fig in ("fig-velocity", "fig-position", "fig-r_c", "fig-psi"):
            assert f'id="{fig}"' in html and f'id="{fig}-zoom"' in html


def test_summary_and_provenance(paper_runs: dict[str, Path]) -> None:
    html = render(paper_runs["paper-v2i-fdi"])
    assert "The platoon was attacked: V2I attack on vehicle 8" in html
    assert "J_DS = 0.25" in html and "J_IS = 0.75" in html
    assert "sha256 matches the findings" in html
    assert "&#34;gains&#34;" in html or "&quot;gains&quot;" in html  # the full configuration
    assert "mode received differs from mode_ref" in html


class Tags(HTMLParser):
    """Every start tag and its attributes."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, list[tuple[str, str | None]]]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, attrs))


def test_log_strings_are_escaped(payload_run: Path) -> None:
    html = render(payload_run)
    parser = Tags()
    parser.feed(html)
    names = {t for t, _ in parser.tags}
    assert "script" not in names and "img" not in names
    assert not [a for _, attrs in parser.tags for a, _ in attrs if a.startswith("on")]
    assert html.count("PWNED") >= 10  # the payload is shown, as text, wherever the id is
    assert "&lt;script&gt;document.title=&#34;PWNED&#34;&lt;/script&gt;" in html
    assert "PWNED" not in re.search(r"<title>(.*?)</title>", html).group(1)


def test_deterministic_but_for_generated_at(paper_runs: dict[str, Path]) -> None:
    a = render(paper_runs["paper-v2x-mixed"], "2026-01-01T00:00:00Z")
    b = render(paper_runs["paper-v2x-mixed"], "2030-06-30T12:34:56Z")
    assert a != b
    assert a.count("2026-01-01T00:00:00Z") == 1
    assert a.replace("2026-01-01T00:00:00Z", "T") == b.replace("2030-06-30T12:34:56Z", "T")
