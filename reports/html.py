"""The self-contained HTML incident report and the audit index.

One file that opens offline: inline CSS (allowed by its sha256 in the page's
Content-Security-Policy), inline SVG figures, no script, no external reference. jinja2
autoescapes every string; strings from a log (vehicle ids, paths, topic names, warnings)
are never marked safe.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Any

import jinja2
from markupsafe import Markup

from reports.plots import figures
from reports.sources import Bundle

HERE = Path(__file__).parent

#: What each source status means, for the provenance table.
STATUS_TEXT = {
    "verified": "sha256 matches the findings",
    "mismatch": "sha256 DIFFERS from the findings (file changed)",
    "unverified": "no sha256 recorded to compare",
    "missing": "not found",
    "unreadable": "unreadable",
    "rejected": "not the replayed trace (ignored)",
    "digest": "digest of the document without generated_at",
}


@lru_cache(maxsize=1)
def css() -> str:
    """The report's style sheet (one line per rule, no trailing newline)."""
    return (HERE / "report.css").read_text(encoding="utf-8").strip()


def csp(style: str) -> str:
    """The Content-Security-Policy: nothing is allowed except this one style block."""
    digest = base64.b64encode(hashlib.sha256(style.encode("utf-8")).digest()).decode("ascii")
    return (f"default-src 'none'; style-src 'sha256-{digest}'; base-uri 'none'; "
            "form-action 'none'")


@lru_cache(maxsize=1)
def environment() -> jinja2.Environment:
    """The template environment: autoescape on for every template, strict undefined."""
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(HERE)),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
    )


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


def _secs(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f} s"


def _vlist(ix: list[int]) -> str:
    return ", ".join(str(i) for i in ix) if ix else "none"


def _cite(src: dict[str, Any]) -> str:
    parts = [src.get("role") or "?"]
    if src.get("columns"):
        parts.append(", ".join(src["columns"]))
    if src.get("row") is not None:
        parts.append(f"row {src['row']}")
    if src.get("topic"):
        parts.append(f"topic {src['topic']}")
    return ": ".join(parts[:2]) + ("; " + "; ".join(parts[2:]) if len(parts) > 2 else "")


def _pretty(data: Any) -> str:
    return json.dumps(data, sort_keys=True, indent=2, allow_nan=False)


def render_report(bundle: Bundle, incidents: dict[str, Any], index_href: str | None = None) -> str:
    """The HTML report of one replay.

    Args:
        bundle: the findings, residual series and trace.
        incidents: the incidents document built from the same bundle.
        index_href: a relative link back to an audit index, if any.
    """
    names = {int(k): v for k, v in ((m["index"], m["name"]) for m in
             ((incidents.get("config") or {}).get("model") or {}).get("modes") or [])}
    figs, leg = figures(bundle, incidents)
    style = css()
    trace_src = bundle.source("trace")
    title_path = (trace_src.path if trace_src and trace_src.path else None) or str(bundle.findings_path)
    quiet = [v["index"] for v in incidents["vehicles"]
             if not [e for e in v["events"] if e["kind"] != "mode_change"]]
    tmpl = environment().get_template("report.html.j2")
    return tmpl.render(
        doc=incidents,
        s=incidents["summary"],
        title=os.path.basename(title_path),
        thresholds=(incidents.get("config") or {}).get("thresholds") or {"J_DS": None, "J_IS": None},
        css=Markup(style),
        csp=Markup(csp(style)),
        figures=figs,
        legend=leg,
        quiet_vehicles=quiet,
        provenance=bundle.findings["trace"].get("source_provenance") or [],
        provenance_json=_pretty(bundle.findings["trace"].get("source_provenance") or []),
        config_json=_pretty(incidents.get("config")),
        options_json=_pretty(incidents.get("evidence_options")),
        status_text=STATUS_TEXT,
        index_href=index_href,
        num=_num, secs=_secs, vlist=_vlist, cite=_cite,
        mode=lambda m: "-" if m is None else (f"{m} ({names[m]})" if m in names else str(m)),
    )


def render_index(summary: dict[str, Any]) -> str:
    """The audit's ``index.html`` from its ``summary.json`` document."""
    style = css()
    tmpl = environment().get_template("index.html.j2")
    return tmpl.render(doc=summary, css=Markup(style), csp=Markup(csp(style)), secs=_secs, vlist=_vlist)


def write_text(text: str, path: str | os.PathLike[str]) -> Path:
    """Write a UTF-8 text file (creating the folder), with ``\\n`` line ends."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", encoding="utf-8", newline="\n") as handle:
        handle.write(text)
    return out
