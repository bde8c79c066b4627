"""``forensic audit``: ingest, replay and report every log found under some paths."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from forensic.cli.app import app, console_err, handle_errors
from forensic.observer import DEFAULT_VARIANT, VARIANTS


def default_workers() -> int:
    """min(2, number of CPUs)."""
    return max(1, min(2, os.cpu_count() or 1))


@app.command("audit")
@handle_errors
def audit_command(
    paths: Annotated[list[Path], typer.Argument(metavar="PATH...", help="Log or trace files, or folders searched recursively.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder: index.html, summary.json, summary.csv, logs/NAME/.")],
    workers: Annotated[int | None, typer.Option("--workers", help="Local worker processes (default min(2, CPUs)).")] = None,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help="Run on a Dask cluster: tcp://HOST:PORT.")] = None,
    fail_on_findings: Annotated[bool, typer.Option("--fail-on-findings", help="Exit 1 when any log shows an attack.")] = False,
    variant: Annotated[str, typer.Option("--variant", help=f"Scheme variant: {', '.join(VARIANTS)}.")] = DEFAULT_VARIANT,
) -> None:
    """Audit many logs: per log findings, residuals, incidents and an HTML report, plus an index.

    Exit codes: 0 done (at least one log audited), 1 with --fail-on-findings when any log
    shows an attack, 2 usage, 3 when nothing was found or no input could be audited.
    """
    from reports.audit import discover, exit_code, output_names, run_jobs
    from reports.audit_index import summary_document, write_index
    from reports.errors import ReportError
    from reports.incidents import utc_now

    if variant not in VARIANTS:
        raise typer.BadParameter(f"{variant!r}; known variants: {', '.join(VARIANTS)}", param_hint="--variant")
    if workers is not None and workers < 1:
        raise typer.BadParameter(f"must be >= 1, got {workers}", param_hint="--workers")
    if workers is not None and scheduler is not None:
        raise typer.BadParameter("give --workers or --scheduler, not both (the cluster has its own workers)",
                                 param_hint="--workers")
    if scheduler is not None and "://" not in scheduler:
        raise typer.BadParameter(f"expected an address like tcp://HOST:PORT, got {scheduler!r}",
                                 param_hint="--scheduler")
    candidates, skipped = discover(paths, out)
    generated_at = utc_now()
    inputs = [p.as_posix() for p in paths]
    if not candidates:
        write_index(summary_document([], skipped, inputs, variant, generated_at), out)
        raise ReportError(f"no logs or traces found in {', '.join(inputs)} ({len(skipped)} file(s) skipped)")
    names = output_names(candidates)
    jobs = [{"path": os.path.abspath(c.path), "display": c.display, "kind": c.kind, "name": name,
             "out": os.path.abspath(out / "logs" / name), "variant": variant, "generated_at": generated_at}
            for c, name in zip(candidates, names, strict=True)]
    where = f"Dask scheduler {scheduler}" if scheduler else f"{workers or default_workers()} local process(es)"
    console_err.print(f"auditing {len(jobs)} input(s) on {where}", markup=False, highlight=False)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console_err, disable=not console_err.is_terminal, transient=True) as progress:
        task = progress.add_task("audit", total=len(jobs))
        rows = run_jobs(jobs, workers or default_workers(), scheduler,
                        on_done=lambda row: progress.advance(task))
    doc = summary_document(rows, skipped, inputs, variant, generated_at)
    written = write_index(doc, out)
    print_summary(doc, Console())
    for r in doc["logs"]:
        if r["status"] != "ok":
            where = "" if r["source"] in r["error"] else f"{r['source']}: "
            console_err.print(f"error: {where}{r['error']}", markup=False, highlight=False)
    c = doc["counts"]
    console_err.print(f"wrote {written['html']}: {c['audited']} audited, {c['errors']} error(s), "
                      f"{c['attacked']} with findings, {c['skipped']} skipped", markup=False, highlight=False)
    code = exit_code(rows, fail_on_findings)
    if code == 3:
        raise ReportError(f"none of the {len(rows)} input(s) could be audited")
    raise typer.Exit(code)


def print_summary(doc: dict, console: Console) -> None:
    """One table row per input: source, status, verdict."""
    table = Table(title=f"audit ({doc['variant']})", title_justify="left", expand=True)
    for col, ratio in (("log", 3), ("status", 1), ("V2X detected", 1), ("V2I isolated", 1),
                       ("first detection", 1), ("report / error", 4)):
        table.add_column(col, overflow="fold", ratio=ratio)
    for r in doc["logs"]:
        if r["status"] == "ok":
            fd = "-" if r["first_detection_s"] is None else f"{r['first_detection_s']:.2f} s"
            table.add_row(escape(r["source"]), "ok", " ".join(map(str, r["v2x_detected"])) or "-",
                          " ".join(map(str, r["v2i_isolated"])) or "-", fd, escape(r["outputs"].get("html", "-")),
                          style="bold red" if r["attacked"] else None)
        else:
            err = r["error"] if len(r["error"]) <= 90 else r["error"][:87] + "..."
            table.add_row(escape(r["source"]), "error", "-", "-", "-", escape(err), style="yellow")
    console.print(table)
