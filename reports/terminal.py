"""The incident report in the terminal (rich): a summary table and the timelines."""

from __future__ import annotations

import re
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from forensic.events import fmt_s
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


def print_report(doc: dict[str, Any], console: Console) -> None:
    """Print the headline, notes, the verdict table and the timelines of vehicles with events."""
    s = doc["summary"]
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
