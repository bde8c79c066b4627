"""The incident report in the terminal (rich): a summary table and the timelines."""

from __future__ import annotations

import re
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from forensic.events import fmt_s
from forensic.trace_values import ns_to_s
from forensic.verdict import Verdict

_LEVEL_STYLE = {"error": "bold red", "warning": "yellow", "info": "cyan"}

#: C0 controls, DEL and C1 controls: never written to a terminal from data.
_CONTROLS = re.compile("[\x00-\x1f\x7f-\x9f]")


def strip_controls(text: str) -> str:
    """Text safe for a terminal: every control character (an escape sequence's ESC, CR, BEL,
    newlines, ...) shown as ``\\xNN`` instead of acting on the terminal; one line."""
    return _CONTROLS.sub(lambda m: f"\\x{ord(m.group()):02x}", text)


class SafeConsole(Console):
    """A rich console that strips control characters from every string it renders (cells of
    tables included), so a vehicle id or path holding an escape sequence cannot drive the
    terminal. Rich's own styling is added after, and still works."""

    def render_str(self, text: str, *args: Any, **kwargs: Any) -> Any:
        return super().render_str(strip_controls(text), *args, **kwargs)


def _cite(src: dict[str, Any]) -> str:
    cols = ",".join(src.get("columns") or [])
    row = f" row {src['row']}" if src.get("row") is not None else ""
    topic = f" {src['topic']}" if src.get("topic") else ""
    return f"{src.get('role')}:{cols}{row}{topic}"


def summary_table(doc: dict[str, Any]) -> Table:
    """Vehicle, verdict, channel, detected at, isolated at (followers and the leader)."""
    table = Table(title="verdicts", title_justify="left")
    for col in ("vehicle", "id", "verdict", "channel", "detected at", "isolated at", "log evidence"):
        table.add_column(col, overflow="fold", no_wrap=col not in ("id", "log evidence"))
    for v in doc["vehicles"]:
        style = {"v2i": "bold red", "v2v": "yellow"}.get(v["verdict"])
        table.add_row(str(v["index"]), escape(v["id"]), v["verdict"] if v["monitored"] else "leader",
                      (v["channel"] or "-").upper(), fmt_s(v["detected_s"]), fmt_s(v["isolated_s"]),
                      escape(", ".join(v["corroboration"]) or "-"), style=style)
    return table


def timeline_table(title: str, events: list[dict[str, Any]]) -> Table:
    """One timeline: time, until, the event's message (coloured by level), source."""
    table = Table(title=title, title_justify="left", show_lines=False, expand=True)
    table.add_column("time", justify="right", no_wrap=True)
    table.add_column("until", justify="right", no_wrap=True)
    table.add_column("event", ratio=4, overflow="fold")
    table.add_column("source", ratio=1, overflow="fold")
    for e in events:
        table.add_row(fmt_s(e["t_s"]), fmt_s(e["end_s"]),
                      f"[{_LEVEL_STYLE.get(e['level'], '')}]{escape(e['message'])}[/]",
                      escape(_cite(e["source"])))
    return table


def print_warnings(doc: dict[str, Any], console: Console) -> None:
    """Print the report's warnings (missing or changed input files), one line each."""
    for w in doc["warnings"]:
        console.print(f"[yellow]warning[/]: {escape(w['source'])}: {escape(w['location'])}: {escape(w['message'])}")


def identity_lines(doc: dict[str, Any]) -> list[str]:
    """The evidence the report is about: each log with its sha256 and size, the time span and
    the tool version (plain text)."""
    ident = doc.get("identity")
    if not ident:
        return []
    out = []
    for lg in ident["logs"]:
        size = f"{lg['size_bytes']} B" if lg.get("size_bytes") is not None else "size -"
        out.append(f"evidence: {lg['path']} ({lg.get('format') or '-'}, {size}, sha256 {lg.get('sha256') or '-'})")
    if ident.get("start_utc"):
        span = f"{ident['start_utc']} to {ident['end_utc']}"
    else:
        span = f"{ns_to_s(ident['t0_ns']):.3f} s to {ns_to_s(ident['t_end_ns']):.3f} s (relative clock)"
    out.append(f"time span: {span}, {ident['duration_s']:.2f} s; forensic {ident['tool_version']}")
    return out


def integrity_lines(doc: dict[str, Any]) -> list[str]:
    """For damaged evidence: what could be read, and each warning with its place and the
    messages it lost (plain text); nothing for intact evidence."""
    integ = doc.get("integrity") or {}
    if integ.get("status") != "damaged":
        return []
    pct = integ.get("readable_percent")
    share = f"{pct:.1f} % of the recording could be read" if pct is not None else "share read unknown"
    out = [f"DAMAGED EVIDENCE: {share}; {integ['messages_lost']} message(s) lost, {integ['rows_damaged']} "
           f"row(s) rejected as damaged, {integ['unread_bytes']} byte(s) unread"
           + ("; the file is truncated" if integ.get("truncated") else "")]
    for w in integ["warnings"]:
        out.append(f"  {w['source']}: {w['location']}: {w['message']} (messages lost: {w['messages_lost']})")
    return out


def print_report(doc: dict[str, Any], console: Console) -> None:
    """Print the evidence's identity, the integrity banner of damaged evidence, the headline,
    notes, the verdict table and the timelines of vehicles with events."""
    s = doc["summary"]
    for line in identity_lines(doc):
        console.print(escape(line), highlight=False)
    for k, line in enumerate(integrity_lines(doc)):
        console.print(f"[bold yellow]{escape(line)}[/]" if k == 0 else f"[yellow]{escape(line)}[/]", highlight=False)
    verdict = Verdict(s["verdict"]) if s.get("verdict") in Verdict._value2member_map_ else (
        Verdict.ATTACK if s.get("attacked") else Verdict.NONE)
    console.print(f"[bold {verdict.colour}]{escape(s['headline'])}[/]")
    for n in doc["notes"]:
        console.print(f"note: {escape(n)}")
    console.print(summary_table(doc))
    if doc["platoon"]["events"]:
        console.print(timeline_table("infrastructure", doc["platoon"]["events"]))
    quiet = []
    for v in doc["vehicles"]:
        if not [e for e in v["events"] if e["kind"] != "mode_change"]:
            quiet.append(str(v["index"]))
            continue
        console.print(timeline_table(f"vehicle {v['index']} ({escape(v['id'])}): {v['verdict']}", v["events"]))
    if quiet:
        console.print(f"vehicles without incident events: {', '.join(quiet)}")
