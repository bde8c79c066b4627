"""One audit from start to finish: discover, guard, run the jobs, write the index, move into place.

The audit creates a fresh temporary folder beside ``--out`` (``.NAME.audit-PID-XXXX``),
writes every output there and, when everything is written, moves its entries into
``--out``: the whole folder when ``--out`` does not exist, else entry by entry into an
existing folder that holds none of them. Nothing that existed before the run is deleted or
overwritten; an interrupted or failed audit removes only its own temporary folder.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from forensic.app.audit import AuditRow, Limits, make_jobs, run_cluster, run_local, stop_on_signals
from forensic.app.discover import OUT_REASON, Candidate, Skipped, discover, output_names
from forensic.app.guard import OutputGuard, OutputRefused
from forensic.app.options import ReplayOptions

#: The entries an audit creates in its output folder.
AUDIT_ENTRIES = ("index.html", "summary.json", "summary.csv", "logs")


@dataclass(frozen=True)
class AuditOutcome:
    """What one audit did.

    Attributes:
        summary: the ``forensic.audit/1`` document written.
        rows: one row per input, in summary order.
        written: ``json``, ``csv``, ``html`` -> final paths.
    """

    summary: dict[str, object]
    rows: tuple[AuditRow, ...]
    written: dict[str, Path]


def check_destination(out: Path, candidates: Sequence[Candidate], options: ReplayOptions,
                      skipped: Sequence[Skipped] = ()) -> None:
    """Refuse an output folder over evidence or over an earlier audit's entries.

    Raises:
        OutputRefused: ``out`` is, or is inside, an input; is not a folder; or already
            holds an entry the audit would create.
    """
    inside = [Path(s.path) for s in skipped if s.reason == OUT_REASON]  # never written over either
    guard = OutputGuard.reading([c.path for c in candidates if c.kind in ("log", "trace")]
                                + [p for _, p in options.input_files()] + inside)
    guard.check("--out", out, folder=True)
    if out.exists():
        clash = [name for name in AUDIT_ENTRIES if os.path.lexists(out / name)]
        if clash:
            raise OutputRefused(f"--out {out}: already holds {', '.join(clash)} (an earlier audit?); the audit "
                                "never overwrites: give a new or empty folder")


def _move_into_place(tmp: Path, out: Path) -> None:
    """Move the audit's entries from ``tmp`` to ``out`` without replacing anything."""
    if not os.path.lexists(out):
        os.rename(tmp, out)
        return
    for name in AUDIT_ENTRIES:
        src = tmp / name
        if not os.path.lexists(src):
            continue
        if os.path.lexists(out / name):
            raise OutputRefused(f"--out {out}: {name} appeared during the audit; the audit's outputs are left in {tmp}")
        os.rename(src, out / name)
    tmp.rmdir()


def run_audit(paths: Sequence[Path], out: Path, options: ReplayOptions, generated_at: str,
              workers: int, scheduler: str | None, limits: Limits,
              on_start: Callable[[int], None] | None = None,
              on_done: Callable[[AuditRow], None] | None = None) -> AuditOutcome:
    """Audit every input under ``paths`` into ``out``.

    Raises:
        OutputRefused: see :func:`check_destination`.
        Interrupted: SIGINT/SIGTERM (workers stopped, the temporary folder removed).
        ConfigError: the Dask scheduler cannot be reached.
    """
    with stop_on_signals():  # from the first step to the last: an interrupt leaves nothing behind
        return _run_audit(paths, out, options, generated_at, workers, scheduler, limits, on_start, on_done)


def _run_audit(paths: Sequence[Path], out: Path, options: ReplayOptions, generated_at: str,
               workers: int, scheduler: str | None, limits: Limits,
               on_start: Callable[[int], None] | None,
               on_done: Callable[[AuditRow], None] | None) -> AuditOutcome:
    from reports.audit_index import summary_document, write_index

    candidates, skipped = discover(paths, out, limits.max_entries)
    check_destination(out, candidates, options, skipped)
    out_parent = Path(os.path.abspath(out)).parent
    out_parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{Path(os.path.abspath(out)).name}.audit-{os.getpid()}-",
                                dir=out_parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; the final folder gets the usual mode
    try:
        names = output_names(candidates)
        jobs = make_jobs(candidates, names, tmp, options, generated_at)
        if on_start is not None:
            on_start(len(jobs))
        rows = run_cluster(jobs, scheduler, on_done) if scheduler else run_local(jobs, workers, limits, on_done)
        for row in rows:  # a log that failed leaves no partial outputs (this run made them)
            if row.status != "ok":
                shutil.rmtree(tmp / "logs" / row.name, ignore_errors=True)
        doc = summary_document([r.to_json() for r in rows], [s.to_json() for s in skipped],
                               [Path(p).as_posix() for p in paths], options.to_json(), generated_at)
        write_index(doc, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _move_into_place(tmp, out)
    written = {"json": out / "summary.json", "csv": out / "summary.csv", "html": out / "index.html"}
    by_name = {r.name: r for r in rows}
    ordered = tuple(by_name[str(r["name"])] for r in doc["logs"])
    return AuditOutcome(doc, ordered, written)


__all__ = ["AUDIT_ENTRIES", "AuditOutcome", "Skipped", "check_destination", "run_audit"]
