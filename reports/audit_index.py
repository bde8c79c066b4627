"""The audit's index: ``summary.json`` (``forensic.audit/1``), ``summary.csv`` and ``index.html``."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from forensic import __version__
from forensic.provenance import dumps_deterministic
from reports.html import render_index, write_text

AUDIT_FORMAT = "forensic.audit/1"

#: Columns of summary.csv, in order.
CSV_COLUMNS = ("name", "source", "kind", "format", "status", "attacked", "v2x_detected", "v2i_isolated",
               "v2v_only", "first_detection_s", "n_vehicles", "duration_s", "warnings", "report", "error",
               "integrity", "readable_percent", "messages_lost", "rows_damaged", "unread_bytes", "verdict")

#: First characters that make a spreadsheet read a cell as a formula (or shift it).
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def summary_document(rows: list[dict[str, Any]], skipped: list[dict[str, str]], inputs: list[str],
                     options: dict[str, Any], generated_at: str) -> dict[str, Any]:
    """The audit summary: counts, one row per input (sorted by source) and what was skipped.

    Args:
        options: the replay options as JSON (``ReplayOptions.to_json``); ``variant`` is
            also kept at the top level.
    """
    logs = sorted(rows, key=lambda r: (r["source"], r["name"]))
    ok = [r for r in logs if r["status"] == "ok"]
    return {
        "format": AUDIT_FORMAT,
        "tool_version": __version__,
        "generated_at": generated_at,
        "inputs": list(inputs),
        "variant": options.get("variant"),
        "options": options,
        "counts": {"found": len(logs), "audited": len(ok), "errors": len(logs) - len(ok),
                   "attacked": sum(1 for r in ok if r.get("attacked")),
                   "model_departure": sum(1 for r in ok if r.get("verdict") == "model_departure"),
                   "damaged": sum(1 for r in ok if r.get("integrity") == "damaged"),
                   "skipped": len(skipped)},
        "logs": logs,
        "skipped": skipped,
    }


def neutralise(cell: str) -> str:
    """A CSV cell a spreadsheet shows as text: a cell starting with ``= + - @``, tab or CR gets
    a leading apostrophe (OWASP's advice against formula injection); control characters other
    than those become spaces."""
    cell = "".join(" " if (ord(c) < 32 and c not in "\t\r") or 127 <= ord(c) < 160 else c for c in cell)
    return "'" + cell if cell.startswith(FORMULA_STARTS) else cell


def _cell(value: Any) -> str:
    return neutralise(_plain(value))


def _plain(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return " ".join(str(v) for v in value)
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def summary_csv(doc: dict[str, Any]) -> str:
    """One CSV row per input (no wall-clock field); every cell neutralised (:func:`neutralise`)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in doc["logs"]:
        values = dict(r)
        values["report"] = (r.get("outputs") or {}).get("html")
        w.writerow([_cell(values.get(c)) for c in CSV_COLUMNS])
    return buf.getvalue()


def write_index(doc: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """Write ``summary.json``, ``summary.csv`` and ``index.html`` into ``out_dir``."""
    return {
        "json": write_text(dumps_deterministic(doc), out_dir / "summary.json"),
        "csv": write_text(summary_csv(doc), out_dir / "summary.csv"),
        "html": write_text(render_index(doc), out_dir / "index.html"),
    }
