"""``forensic report``: incident timelines from findings, in the terminal, JSON, HTML and MCAP."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forensic.app.flags import REPORT_FLAGS
from forensic.app.guard import OutputGuard
from forensic.cli.app import app, console_err, flag_errors, handle_errors, output_guard, write_stdout


@app.command("report")
@handle_errors
@flag_errors(REPORT_FLAGS)
def report_command(
    findings: Annotated[Path, typer.Argument(metavar="FINDINGS", help="Findings file from `forensic replay` (FINDINGS.json).")],
    html: Annotated[Path | None, typer.Option("--html", help="Write the self-contained HTML report here.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the incidents (forensic.incidents/1) here; '-' for stdout.")] = None,
    mcap: Annotated[Path | None, typer.Option("--mcap", help="Write residual, flag and incident channels as MCAP (for Foxglove).")] = None,
    trace: Annotated[Path | None, typer.Option("--trace", help="Read this trace instead of the one the findings name.")] = None,
) -> None:
    """Summarise findings as per-vehicle incident timelines with evidence from the log.

    The residual series is read from beside the findings and the trace from the path the
    findings record; each is checked (a regular file, its recorded size and sha256) before
    it is read, and a changed, missing or irregular file is a warning and is not read.
    """
    from forensic.app.pipeline import build_report
    from forensic.findings import residuals_path_for
    from forensic.provenance import dumps_deterministic
    from reports.html import render_report, write_text
    from reports.incidents import write_incidents
    from reports.mcap_export import export_mcap
    from reports.terminal import SafeConsole, print_report, print_warnings

    json_file = None if json_out is None or str(json_out) == "-" else json_out
    outputs = [("--html", html), ("--json", json_file), ("--mcap", mcap)]
    output_guard([findings, trace, residuals_path_for(findings)]).check_all(outputs)
    bundle, doc = build_report(findings, trace)
    # The files the findings named (already checked: an irregular one was not read).
    OutputGuard.reading([Path(src.path) for src in bundle.sources if src.path is not None]).check_all(outputs)
    print_warnings(doc, console_err)
    to_stdout = json_out is not None and str(json_out) == "-"
    if to_stdout:
        write_stdout(dumps_deterministic(doc))
    else:
        print_report(doc, SafeConsole())
    wrote = []
    if json_file is not None:
        wrote.append(str(write_incidents(doc, json_file)))
    if html is not None:
        wrote.append(str(write_text(render_report(bundle, doc), html)))
    if mcap is not None:
        wrote.append(str(export_mcap(bundle, doc, mcap)))
    if wrote:
        console_err.print(f"wrote {', '.join(wrote)}", markup=False, highlight=False)
