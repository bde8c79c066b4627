"""Batch audit: find logs and traces, ingest, replay and report each, in parallel.

The audit drives the whole pipeline per input (ingest -> trace -> replay -> findings ->
report). The replay is the one in :mod:`forensic.replay`; the report is built from the
files the replay wrote, exactly as ``forensic report`` builds it.

Inputs are found in files and folders recursively, in sorted order:

- ``*.parquet`` with ``forensic.trace`` metadata: a trace, replayed as is;
- a folder holding ``metadata.yaml``: a ROS 2 bag, one log;
- a folder of per-vehicle V2X logs (CARMA bags, CAM logs, ODE BSM files): one recording;
- any other file: a log for the ingester registry (``--format auto`` sniffing); a file no
  ingester recognises is listed with its error.

Skipped: hidden entries (``.*``), the output folder, documents and images (see
:data:`SKIP_SUFFIXES`), the tool's own outputs (residual series, findings, incidents
and audit summaries), and, inside folders, reference drives (NGSIM tables, EPA cycles:
:data:`REFERENCE_FORMATS`), which have no V2X channels to audit.

Jobs run on a ``concurrent.futures`` executor: local processes by default, or a Dask
cluster (``distributed.Client(address).get_executor()``); both take the same path.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import multiprocessing.context
import os
import re
import socket
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from forensic.errors import ForensicError
from reports.errors import ReportError

#: File suffixes that are never logs (documentation, images, reports).
SKIP_SUFFIXES = frozenset({
    ".md", ".rst", ".html", ".htm", ".pdf", ".png", ".jpg", ".jpeg", ".gif", ".svg",  # documents, images
    ".py", ".sh", ".toml", ".yaml", ".yml", ".ini", ".cfg", ".msg", ".j2", ".css", ".js",  # code, configuration
})

#: Keys of every summary row (error rows hold None where nothing is known).
ROW_KEYS = ("name", "source", "kind", "format", "status", "error", "attacked", "headline", "v2x_detected",
            "v2i_isolated", "v2v_only", "first_detection_s", "corroborated", "evidence_without_detection",
            "n_vehicles", "duration_s", "warnings", "source_sha256", "outputs")

#: Files of one log's outputs, in ``DIR/logs/NAME/``.
OUTPUT_FILES = {"findings": "findings.json", "residuals": "findings.residuals.parquet",
                "incidents": "incidents.json", "html": "report.html", "trace": "trace.parquet"}

#: The longest output name before it is shortened (plus a hash).
MAX_NAME = 80


@dataclass(frozen=True)
class Candidate:
    """One input to audit.

    Attributes:
        path: the file, or the ROS 2 bag folder.
        display: the path as shown in the summary (as found from the given PATH).
        rel: its path relative to the PATH it was found under (the name's source).
        kind: ``trace`` (a forensic trace), ``log`` (for the ingesters) or ``missing``.
    """

    path: Path
    display: str
    rel: str
    kind: str


def _parquet_kind(path: Path) -> str | None:
    try:
        kv = pq.read_metadata(path).metadata or {}
    except Exception:  # not Parquet after all: let the ingesters try
        return None
    if b"forensic.trace" in kv:
        return "trace"
    if b"forensic.residuals" in kv:
        return "output"
    return None


def _is_own_json(path: Path) -> bool:
    try:
        if path.stat().st_size > 50_000_000:
            return False
        with open(path, "rb") as handle:
            head = handle.read(4096)
        if b'"format"' not in head and b"forensic." not in head:
            return False
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and str(doc.get("format", "")).startswith("forensic.")


def _classify(path: Path) -> str | None:
    """``trace``, ``log``, or None (skipped) for a file."""
    suffix = path.suffix.lower()
    if suffix in SKIP_SUFFIXES:
        return None
    if suffix == ".parquet":
        kind = _parquet_kind(path)
        if kind == "output":
            return None
        if kind == "trace":
            return "trace"
    if suffix == ".json" and _is_own_json(path):
        return None
    return "log"


#: Ingester formats that hold reference drives (trajectories, drive cycles), not V2X logs.
REFERENCE_FORMATS = frozenset({"ngsim", "epa"})


def _reference_format(path: Path) -> str | None:
    """The format name if ``path`` sniffs as a reference drive (NGSIM table, EPA cycle).

    Found in a folder, such a file is skipped with its reason rather than listed as a failed
    log: it has no V2X channels and no infrastructure mode to audit. Named explicitly on the
    command line it is still audited (and its error says what is missing).
    """
    from ingest.registry import load_all, read_head

    try:
        head = read_head(path)
        hits = [name for name, ing in load_all().items() if ing.sniff(path, head)]
    except ForensicError:
        return None
    return hits[0] if len(hits) == 1 and hits[0] in REFERENCE_FORMATS else None


def _per_vehicle_recording(folder: Path) -> bool:
    """A folder of per-vehicle V2X logs of one drive (CARMA, CAM, ODE BSM): audited as one log."""
    from ingest.registry import per_vehicle_format

    try:
        return per_vehicle_format(folder) is not None
    except ForensicError:
        return False


def discover(paths: Sequence[Path], out_dir: Path) -> tuple[list[Candidate], list[dict[str, str]]]:
    """Find the inputs under ``paths``.

    Returns:
        ``(candidates sorted by display path, skipped [{"path", "reason"}])``. A PATH that
        does not exist is a candidate of kind ``missing`` (listed with its error).
    """
    out_res = out_dir.resolve()
    found: dict[Path, Candidate] = {}
    skipped: list[dict[str, str]] = []

    def add(path: Path, display: str, rel: str, kind: str) -> None:
        key = path.resolve()
        if key not in found:
            found[key] = Candidate(path, display, rel, kind)

    def inside_out(p: Path) -> bool:
        r = p.resolve()
        return r == out_res or out_res in r.parents

    def walk(folder: Path, root: Path) -> None:
        for entry in sorted(folder.iterdir(), key=lambda e: e.name):
            if entry.name.startswith(".") or inside_out(entry):
                continue
            rel = entry.relative_to(root).as_posix()
            display = entry.as_posix()
            if entry.is_dir():
                if (entry / "metadata.yaml").is_file() or _per_vehicle_recording(entry):
                    add(entry, display, rel, "log")
                else:
                    walk(entry, root)
            elif entry.is_file():
                kind = _classify(entry)
                reference = _reference_format(entry) if kind == "log" else None
                if kind is None:
                    skipped.append({"path": display, "reason": "not a log (document, code, image or forensic output)"})
                elif reference is not None:
                    skipped.append({"path": display, "reason": (
                        f"reference drive ({reference}): no V2X channels to audit; ingest it with "
                        "`forensic ingest` and use it as `forensic simulate --profile`")})
                else:
                    add(entry, display, rel, kind)

    for given in paths:
        p = Path(given)
        if not p.exists():
            found.setdefault(Path(os.path.abspath(p)), Candidate(p, p.as_posix(), p.name or p.as_posix(), "missing"))
        elif p.is_dir() and not (p / "metadata.yaml").is_file():
            walk(p, p)
        else:
            kind = "log" if p.is_dir() else (_classify(p) or "log")
            add(p, p.as_posix(), p.name, kind)
    return sorted(found.values(), key=lambda c: (c.display, c.rel)), sorted(skipped, key=lambda s: s["path"])


def slug(rel: str) -> str:
    """A file-system-safe name for a relative path: ``a/b c.mcap`` -> ``a__b_c.mcap``."""
    parts = [re.sub(r"[^A-Za-z0-9._-]+", "_", part).strip("._") or "_" for part in rel.split("/")]
    return "__".join(parts)


def output_names(candidates: Sequence[Candidate]) -> list[str]:
    """Deterministic, collision-safe output names, one per candidate (in order).

    The slug of the relative path; where two slugs coincide (ignoring case) or a slug is
    longer than :data:`MAX_NAME`, an 8-hex sha256 of the displayed path is appended.
    """
    base = [slug(c.rel) for c in candidates]
    counts: dict[str, int] = {}
    for b in base:
        counts[b.lower()] = counts.get(b.lower(), 0) + 1
    out = []
    for c, b in zip(candidates, base, strict=True):
        if counts[b.lower()] > 1 or len(b) > MAX_NAME:
            b = f"{b[:MAX_NAME]}-{hashlib.sha256(c.display.encode('utf-8')).hexdigest()[:8]}"
        out.append(b)
    return out


def audit_one(job: dict[str, Any]) -> dict[str, Any]:
    """Ingest (if a log), replay and report one input; never raises.

    Args:
        job: ``path``, ``display``, ``kind``, ``name``, ``out`` (its output folder),
            ``variant``, ``generated_at``.

    Returns:
        Its summary row (``status`` ``ok`` or ``error`` with ``error``).
    """
    row: dict[str, Any] = dict.fromkeys(ROW_KEYS)
    row.update(name=job["name"], source=job["display"], kind=job["kind"], status="error")
    try:
        row.update(_audit(job, row))
        row["status"] = "ok"
    except ForensicError as err:
        row["error"] = str(err)
    except ImportError as err:
        row["error"] = f"ingester registry unavailable ({type(err).__name__}: {err})"
    except Exception as err:  # one bad log never stops the audit
        row["error"] = f"internal error while auditing {job['display']}: {type(err).__name__}: {err}"
    if row["error"] and job["path"] != job["display"]:
        row["error"] = row["error"].replace(job["path"], job["display"])
    if row["status"] != "ok":
        out = Path(job["out"])
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
    return row


def _audit(job: dict[str, Any], row: dict[str, Any]) -> dict[str, Any]:
    from forensic.findings import write_findings
    from forensic.observer import BankConfig
    from forensic.provenance import dumps_deterministic, sha256_file
    from forensic.replay import model_of, replay
    from forensic.trace import read_trace, write_trace
    from reports.html import render_report, write_text
    from reports.incidents import build_incidents
    from reports.sources import load_bundle

    out = Path(job["out"])
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUT_FILES.values():
        (out / name).unlink(missing_ok=True)
    path = Path(job["path"])
    if job["kind"] == "missing":
        raise ReportError(f"{job['display']}: no such file or folder")
    if job["kind"] == "trace":
        row["format"] = "forensic.trace"
        trace_path = path
        trace = read_trace(trace_path)
    else:
        from ingest.registry import IngestOptions, detect_format, ingest_sources

        fmt = detect_format(path)
        row["format"] = fmt
        ingested = ingest_sources([path], fmt, IngestOptions())
        trace_path = write_trace(ingested, out / OUTPUT_FILES["trace"])
        trace = read_trace(trace_path)
    if trace.frame["mode_ref"].null_count() == trace.frame.height:
        raise ReportError(f"{job['display']}: no mode_ref in the trace (the infrastructure's mode was not "
                          "recorded); replay it alone with `forensic replay TRACE --out F.json --mode MODE`")
    source_sha = sha256_file(path) if path.is_file() else None
    config = BankConfig(variant=job["variant"], model=model_of(trace))
    result = replay(trace, config)
    findings_path = out / OUTPUT_FILES["findings"]
    write_findings(result, trace, trace_path, findings_path)
    bundle = load_bundle(findings_path)
    doc = build_incidents(bundle, generated_at=job["generated_at"])
    write_text(dumps_deterministic(doc), out / OUTPUT_FILES["incidents"])
    write_text(render_report(bundle, doc, index_href="../../index.html"), out / OUTPUT_FILES["html"])
    s = doc["summary"]
    rel = {k: f"logs/{job['name']}/{v}" for k, v in OUTPUT_FILES.items()
           if (out / v).is_file()}
    return {
        "attacked": s["attacked"], "headline": s["headline"],
        "v2x_detected": bundle.findings["summary"]["v2x_detected"],
        "v2i_isolated": s["v2i"], "v2v_only": s["v2v"],
        "first_detection_s": s["first_detection_s"],
        "corroborated": s["corroborated"], "evidence_without_detection": s["evidence_without_detection"],
        "n_vehicles": doc["trace"]["n_vehicles"], "duration_s": doc["trace"]["duration_s"],
        "warnings": doc["trace"]["warnings"], "source_sha256": source_sha,
        "outputs": dict(sorted(rel.items())),
    }


def _mp_context() -> multiprocessing.context.BaseContext:
    """Fresh worker processes that start fast and safely.

    ``forkserver`` where available: one server process imports the pipeline once and
    forks the workers from that clean, single-purpose process (forking the CLI process
    itself, with its threads, is unsafe with polars); ``spawn`` elsewhere.
    """
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["reports.audit"])
        return ctx
    return multiprocessing.get_context("spawn")


def _probe(scheduler: str) -> None:
    """Fail fast on a refused ``tcp://HOST:PORT`` (the Dask client would retry until its timeout).

    Raises:
        ReportError: the address is malformed or refuses connections.
    """
    m = re.fullmatch(r"tcp://\[?([^\]/]+?)\]?:(\d+)/?", scheduler)
    if m is None:
        return
    try:
        socket.create_connection((m.group(1), int(m.group(2))), timeout=5).close()
    except OSError as err:
        raise ReportError(f"--scheduler {scheduler}: cannot connect ({err.strerror or err})") from None


def make_executor(workers: int, scheduler: str | None) -> tuple[Executor, Callable[[], None]]:
    """A local process pool, or a Dask cluster's executor; and how to close it.

    Raises:
        ReportError: the scheduler cannot be reached or distributed is not installed.
    """
    if scheduler is None:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context())
        return pool, lambda: pool.shutdown(wait=True, cancel_futures=True)
    try:
        import distributed
    except ImportError as err:
        raise ReportError(f"--scheduler needs dask distributed ({err})") from None
    _probe(scheduler)
    try:
        client = distributed.Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as err:
        raise ReportError(f"--scheduler {scheduler}: cannot connect ({type(err).__name__}: {err})") from None
    executor = client.get_executor()

    def close() -> None:
        executor.shutdown(wait=True)
        client.close()

    return executor, close


def run_jobs(jobs: Sequence[dict[str, Any]], workers: int, scheduler: str | None,
             on_done: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run :func:`audit_one` over the jobs; rows in job order.

    A local worker process that dies (a crash in a native library) breaks the pool: the
    unfinished jobs are then re-run one per fresh process, so only the log that crashes
    again is listed as an error.

    Raises:
        ReportError: the executor cannot be created.
    """
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    retry: list[int] = []
    executor, close = make_executor(workers, scheduler)
    try:
        futures: dict[Future[dict[str, Any]], int] = {executor.submit(audit_one, job): k for k, job in enumerate(jobs)}
        for fut in as_completed(futures):
            k = futures[fut]
            try:
                rows[k] = fut.result()
            except BrokenProcessPool:
                retry.append(k)
                continue
            except Exception as err:  # a cluster-side failure (worker killed, lost connection)
                rows[k] = _failed(jobs[k], f"worker failed: {type(err).__name__}: {err}")
            if on_done is not None:
                on_done(rows[k])
    finally:
        close()
    for k in sorted(retry):
        rows[k] = _isolated(jobs[k])
        if on_done is not None:
            on_done(rows[k])
    return [r for r in rows if r is not None]


def _failed(job: dict[str, Any], error: str) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(ROW_KEYS)
    row.update(name=job["name"], source=job["display"], kind=job["kind"], status="error", error=error)
    return row


def _isolated(job: dict[str, Any]) -> dict[str, Any]:
    pool = ProcessPoolExecutor(max_workers=1, mp_context=_mp_context())
    try:
        return pool.submit(audit_one, job).result()
    except BrokenProcessPool:
        return _failed(job, "the worker process died while auditing this log (a crash in a reader library)")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def exit_code(rows: Sequence[dict[str, Any]], fail_on_findings: bool) -> int:
    """The audit's exit code (docs/reports.md).

    3 when nothing was found or no input could be audited; else 1 when
    ``fail_on_findings`` and any audited log has findings; else 0. Per-log errors beside
    audited logs are listed, not an exit code.
    """
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return 3
    if fail_on_findings and any(r.get("attacked") for r in ok):
        return 1
    return 0
