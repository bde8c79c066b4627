"""``forensic report``: incident timelines from findings, in the terminal, JSON, HTML and MCAP."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from forensic.cli.app import app, console_err, handle_errors, refuse_overwriting_inputs, write_stdout


@app.command("report")
@handle_errors
def report_command(
    findings: Annotated[Path, typer.Argument(metavar="FINDINGS", help="Findings file from `forensic replay` (FINDINGS.json).")],
    html: Annotated[Path | None, typer.Option("--html", help="Write the self-contained HTML report here.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the incidents (forensic.incidents/1) here; '-' for stdout.")] = None,
    mcap: Annotated[Path | None, typer.Option("--mcap", help="Write residual, flag and incident channels as MCAP (for Foxglove).")] = None,
    trace: Annotated[Path | None, typer.Option("--trace", help="Read this trace instead of the one the findings name.")] = None,
) -> None:
    """Summarise findings as per-vehicle incident timelines with evidence from the log.

    The residual series is read from beside the findings and the trace from the path the
    findings record (its sha256 is checked; a changed or missing file is a warning).
    """
    from forensic.findings import residuals_path_for
    from forensic.provenance import dumps_deterministic
    from reports.html import render_report, write_text
    from reports.incidents import build_incidents, write_incidents
    from reports.mcap_export import export_mcap
    from reports.sources import load_bundle
    from reports.terminal import print_report, print_warnings

    json_file = None if json_out is None or str(json_out) == "-" else json_out
    refuse_overwriting_inputs([findings, trace, residuals_path_for(findings)],
                              [("--html", html), ("--json", json_file), ("--mcap", mcap)])
    bundle = load_bundle(findings, trace)
    read = [src.path for src in bundle.sources if src.path is not None]
    refuse_overwriting_inputs([Path(p) for p in read], [("--html", html), ("--json", json_file), ("--mcap", mcap)])
    doc = build_incidents(bundle)
    print_warnings(doc, console_err)
    to_stdout = json_out is not None and str(json_out) == "-"
    if to_stdout:
        write_stdout(dumps_deterministic(doc))
    else:
        print_report(doc, Console())
    wrote = []
    if json_out is not None and not to_stdout:
        wrote.append(str(write_incidents(doc, json_out)))
    if html is not None:
        wrote.append(str(write_text(render_report(bundle, doc), html)))
    if mcap is not None:
        wrote.append(str(export_mcap(bundle, doc, mcap)))
    if wrote:
        console_err.print(f"wrote {', '.join(wrote)}", markup=False, highlight=False)
