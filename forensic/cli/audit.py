"""``forensic audit``: ingest, replay and report every log found under some paths."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from forensic.app.audit import DEFAULT_LOG_MEMORY_MB, DEFAULT_LOG_TIMEOUT_S, Limits
from forensic.app.discover import MAX_ENTRIES
from forensic.app.options import DEFAULT_GAP_S
from forensic.cli.app import EXIT_INTERRUPTED, app, console_err, fail, handle_errors, one_line
from forensic.cli.replay_options import (
    FalseAlarmsOpt,
    GainsOpt,
    GapOpt,
    IsolatorStartOpt,
    JdsOpt,
    JisOpt,
    ModelOpt,
    ModeOpt,
    ThresholdPolicyOpt,
    ThresholdsOpt,
    V2vLossOpt,
    VariantOpt,
    replay_options,
)
from forensic.observer import DEFAULT_VARIANT
from forensic.verdict import Verdict


def default_workers() -> int:
    """The number of cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform
        return max(1, os.cpu_count() or 1)


@app.command("audit")
@handle_errors
def audit_command(
    paths: Annotated[list[Path], typer.Argument(metavar="PATH...", help="Log or trace files, or folders searched recursively.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (new, or one holding no earlier audit): index.html, summary.json, summary.csv, logs/NAME-HASH/.")],
    workers: Annotated[int | None, typer.Option("--workers", help="Local worker processes, long-lived, one log at a time each (default: the cores available).")] = None,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help="Run on a Dask cluster: tcp://HOST:PORT.")] = None,
    fail_on_findings: Annotated[bool, typer.Option("--fail-on-findings", help="Exit 1 when any log's verdict is an attack.", metavar="")] = False,
    log_timeout: Annotated[float, typer.Option("--log-timeout", help="Seconds one log may take in a local worker; then it is stopped and listed as an error.")] = DEFAULT_LOG_TIMEOUT_S,
    log_memory: Annotated[int, typer.Option("--log-memory", help="Address-space limit of a local worker, MiB; a log over it is listed as an error.")] = DEFAULT_LOG_MEMORY_MB,
    max_entries: Annotated[int, typer.Option("--max-entries", help="Folder entries the search looks at, at most; the rest is listed as not searched.")] = MAX_ENTRIES,
    variant: VariantOpt = DEFAULT_VARIANT,
    gains: GainsOpt = None,
    thresholds: ThresholdsOpt = None,
    j_ds: JdsOpt = None,
    j_is: JisOpt = None,
    mode: ModeOpt = None,
    gap_s: GapOpt = DEFAULT_GAP_S,
    isolator_start: IsolatorStartOpt = None,
    v2v_loss: V2vLossOpt = None,
    threshold_policy: ThresholdPolicyOpt = "auto",
    false_alarms_per_hour: FalseAlarmsOpt = 0.3,
    model: ModelOpt = None,
) -> None:
    """Audit many logs: per log findings, residuals, incidents and an HTML report, plus an index.

    Takes every option of `forensic replay`. Exit codes: 0 done (at least one log audited),
    1 with --fail-on-findings when any log's verdict is an attack, 2 usage, 3 when nothing
    was found or no input could be audited, 130/143 interrupted (SIGINT/SIGTERM).
    """
    from forensic.app.audit import Interrupted, exit_code
    from forensic.app.audit_run import run_audit
    from reports.errors import ReportError
    from reports.incidents import utc_now

    options = replay_options(variant, gains, thresholds, j_ds, j_is, mode, gap_s, isolator_start, v2v_loss,
                             threshold_policy, false_alarms_per_hour, model)
    if workers is not None and workers < 1:
        raise typer.BadParameter(f"must be >= 1, got {workers}", param_hint="--workers")
    if workers is not None and scheduler is not None:
        raise typer.BadParameter("give --workers or --scheduler, not both (the cluster has its own workers)",
                                 param_hint="--workers")
    if scheduler is not None and "://" not in scheduler:
        raise typer.BadParameter(f"expected an address like tcp://HOST:PORT, got {scheduler!r}",
                                 param_hint="--scheduler")
    limits = Limits(timeout_s=log_timeout, memory_mb=log_memory, max_entries=max_entries)
    try:
        limits.validate()
    except ValueError as err:
        hint = "--log-timeout" if "time" in str(err) else "--log-memory" if "memory" in str(err) else "--max-entries"
        raise typer.BadParameter(str(err), param_hint=hint) from None
    n_workers = workers or default_workers()
    where = f"Dask scheduler {scheduler}" if scheduler else f"{n_workers} local process(es)"
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console_err, disable=not console_err.is_terminal, transient=True) as progress:
        task = progress.add_task("audit", total=None)

        def started(n: int) -> None:
            progress.update(task, total=n)
            console_err.print(f"auditing {n} input(s) on {where}", markup=False, highlight=False)

        try:
            outcome = run_audit(paths, out, options, utc_now(), n_workers, scheduler, limits,
                                on_start=started, on_done=lambda row: progress.advance(task))
        except Interrupted as stop:
            progress.stop()
            fail(f"interrupted by {stop}: every worker stopped; nothing written to {out}")
            raise typer.Exit(EXIT_INTERRUPTED if stop.signum == 2 else 128 + stop.signum) from None
    doc = outcome.summary
    print_summary(doc)
    for r in outcome.rows:
        if r.status != "ok" and r.error:
            fail(r.error)
    c: dict[str, Any] = doc["counts"]  # type: ignore[assignment]
    if not outcome.rows:
        raise ReportError(f"no logs or traces found in {', '.join(p.as_posix() for p in paths)} "
                          f"({c['skipped']} entries skipped; {outcome.written['json']} lists them)")
    console_err.print(f"wrote {outcome.written['html']}: {c['audited']} audited, {c['errors']} error(s), "
                      f"{c['attacked']} with an attack, {c['model_departure']} with model departures only, "
                      f"{c.get('damaged', 0)} damaged (read in part), {c['skipped']} skipped", markup=False, highlight=False)
    code = exit_code(outcome.rows, fail_on_findings)
    if code == 3:
        raise ReportError(f"none of the {len(outcome.rows)} input(s) could be audited")
    raise typer.Exit(code)


def print_summary(doc: dict[str, Any], console: Console | None = None) -> None:
    """One table row per input: source, status, verdict (coloured by the verdict)."""
    from reports.terminal import SafeConsole

    console = console or SafeConsole()
    table = Table(title=f"audit ({doc['variant']})", title_justify="left", expand=True)
    for col, ratio in (("log", 3), ("status", 1), ("integrity", 2), ("verdict", 1), ("V2X detected", 1),
                       ("V2I isolated", 1), ("first detection", 1), ("report / error", 4)):
        table.add_column(col, overflow="fold", ratio=ratio)
    for r in doc["logs"]:
        if r["status"] == "ok":
            verdict = Verdict(r.get("verdict") or ("attack" if r.get("attacked") else "none"))
            fd = "-" if r["first_detection_s"] is None else f"{r['first_detection_s']:.2f} s"
            damaged = r.get("integrity") == "damaged"
            pct = r.get("readable_percent")
            integ = (f"damaged: {'-' if pct is None else f'{pct:.1f} %'} read, {r.get('warnings') or 0} warning(s), "
                     f"{r.get('messages_lost') or 0} lost" if damaged else f"{r.get('warnings') or 0} warning(s)")
            style = f"bold {verdict.colour}" if verdict.flagged else ("dark_orange" if damaged else None)
            table.add_row(escape(r["source"]), "damaged" if damaged else "ok", integ, str(verdict),
                          " ".join(map(str, r["v2x_detected"])) or "-", " ".join(map(str, r["v2i_isolated"])) or "-",
                          fd, escape(r["outputs"].get("html", "-")), style=style)
        else:
            err = one_line(r["error"] or "")
            err = err if len(err) <= 90 else err[:87] + "..."
            table.add_row(escape(r["source"]), "error", "-", "-", "-", "-", "-", escape(err), style="yellow")
    console.print(table)
