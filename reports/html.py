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

from forensic.trace_values import ns_to_s
from reports.incidents import evidence_identity
from reports.plots import attack_window, figures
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


def csp(style: str, *more: str) -> str:
    """The Content-Security-Policy: nothing is allowed except these style blocks."""
    digests = " ".join(f"'sha256-{base64.b64encode(hashlib.sha256(x.encode('utf-8')).digest()).decode('ascii')}'"
                       for x in (style, *more))
    return (f"default-src 'none'; style-src {digests}; base-uri 'none'; "
            "form-action 'none'")


def css_string(text: str) -> str:
    """``text`` as a CSS string literal: every character but letters, digits, space and
    ``.,_-()`` as a hex escape (six digits and the space that ends it), so a string from a log cannot end the string or the rule."""
    safe = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 .,_-()")
    return '"' + "".join(ch if ch in safe else f"\\{ord(ch):06x} " for ch in text) + '"'


def print_css(identity: dict[str, Any]) -> str:
    """The page header of the printed report: the log's identity on every page, page numbers."""
    logs = identity.get("logs") or []
    sha = next((lg["sha256"] for lg in logs if lg.get("sha256")), None)
    more = f" (+{len(logs) - 1} more)" if len(logs) > 1 else ""
    head = f"{identity['label']}{more} / sha256 {sha or '-'}"
    tool = f"forensic {identity['tool_version']} incident report"
    return ("@page{size:A4;margin:16mm 12mm 14mm 12mm;"
            f"@top-left{{content:{css_string(head)};font-size:7pt;color:#333}}"
            f"@bottom-left{{content:{css_string(tool)};font-size:7pt;color:#333}}"
            '@bottom-right{content:"page " counter(page) " of " counter(pages);font-size:7pt;color:#333}}')


def _size(n: int | None) -> str:
    if n is None:
        return "-"
    if n < 1024:
        return f"{n} B"
    return f"{n / 1024:.1f} KiB ({n} B)" if n < 1024 * 1024 else f"{n / 1048576:.1f} MiB ({n} B)"


def _span(identity: dict[str, Any]) -> str:
    dur = f"{identity['duration_s']:.2f} s"
    if identity.get("start_utc"):
        return f"{identity['start_utc']} to {identity['end_utc']} ({dur})"
    return (f"{ns_to_s(identity['t0_ns']):.3f} s to {ns_to_s(identity['t_end_ns']):.3f} s on the log's relative clock "
            f"({dur}; t0_ns = {identity['t0_ns']})")


#: The figure an event refers to, by category (infrastructure and data: the kinematics).
PLOT_OF_CATEGORY = {"detection": "r_c", "isolation": "psi", "corroboration": "velocity", "data": "velocity",
                    "infrastructure": "velocity"}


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
    ident = incidents.get("identity") or evidence_identity(bundle)
    integ = incidents.get("integrity") or {"status": "unknown", "inputs": [], "warnings": []}
    printed = print_css(ident)
    quiet = [v["index"] for v in incidents["vehicles"]
             if not [e for e in v["events"] if e["kind"] != "mode_change"]]
    keys = {f.key for f in figs}
    window = attack_window(incidents, float(bundle.findings["trace"].get("duration_s") or 1.0)) \
        if any(f.zoom for f in figs) else None

    def plot_links(e: dict[str, Any]) -> list[str]:
        key = PLOT_OF_CATEGORY.get(e["category"], "velocity")
        if key not in keys:
            key = next((k for k in ("r_c", "velocity") if k in keys), "")
        if not key:
            return []
        out = [f"fig-{key}"]
        if window is not None and window[0] <= e["t_s"] <= window[1] and f"{key}-zoom" in keys:
            out.append(f"fig-{key}-zoom")
        return out

    pct = integ.get("readable_percent")
    tmpl = environment().get_template("report.html.j2")
    return tmpl.render(
        doc=incidents,
        s=incidents["summary"],
        title=ident["label"],
        ident=ident,
        integ=integ,
        readable=(f"{pct:.1f} % of the recording could be read" if pct is not None
                  else "the share that could be read is unknown"),
        span=_span(ident),
        size=_size,
        print_css=Markup(printed),
        timeline_vehicles={v["index"] for v in incidents["vehicles"] if v["index"] not in quiet},
        plot_links=plot_links,
        event_id=lambda i, k: f"ev-{i}-{k}",
        zoom_keys=[f.key for f in figs if f.zoom],
        window=window,
        thresholds=(incidents.get("config") or {}).get("thresholds") or {"J_DS": None, "J_IS": None},
        css=Markup(style),
        csp=Markup(csp(style, printed)),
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
