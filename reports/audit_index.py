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
               "v2v_only", "first_detection_s", "n_vehicles", "duration_s", "warnings", "report", "error")


def summary_document(rows: list[dict[str, Any]], skipped: list[dict[str, str]], inputs: list[str],
                     variant: str, generated_at: str) -> dict[str, Any]:
    """The audit summary: counts, one row per input (sorted by source) and what was skipped."""
    logs = sorted(rows, key=lambda r: (r["source"], r["name"]))
    ok = [r for r in logs if r["status"] == "ok"]
    return {
        "format": AUDIT_FORMAT,
        "tool_version": __version__,
        "generated_at": generated_at,
        "inputs": list(inputs),
        "variant": variant,
        "counts": {"found": len(logs), "audited": len(ok), "errors": len(logs) - len(ok),
                   "attacked": sum(1 for r in ok if r.get("attacked")), "skipped": len(skipped)},
        "logs": logs,
        "skipped": skipped,
    }


def _cell(value: Any) -> str:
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
    """One CSV row per input (no wall-clock field)."""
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
