"""The batch audit: every input through the pipeline, each in its own bounded worker.

Evidence safety (docs/evidence-safety.md): the audit writes only into a folder it creates
in this run (a fresh temporary folder beside ``--out``) and moves its entries into place at
the end, never over an existing entry; nothing it did not create is deleted or
overwritten.

Bounded resources: locally the logs run on long-lived worker processes (forked from a
preloaded server; imports and the compiled kernel paid once per worker), one log at a time
each, under a per-log time limit and an address-space limit (:class:`Limits`); a log that
exceeds one, or crashes its worker, becomes an error row naming it, a fresh worker takes
the next log, and the others finish. SIGINT and SIGTERM stop every worker before the command exits. On a Dask cluster
(``--scheduler``) the cluster's own worker limits apply.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import multiprocessing.context
import os
import re
import signal
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, as_completed
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from types import FrameType
from typing import Any

from forensic.app.discover import MAX_ENTRIES, Candidate
from forensic.app.options import ReplayOptions
from forensic.errors import ConfigError, ForensicError
from ingest.registry import INGESTER_MODULES

#: Defaults of the per-log limits (``--log-timeout``, ``--log-memory``).
DEFAULT_LOG_TIMEOUT_S = 600.0
DEFAULT_LOG_MEMORY_MB = 4096


@dataclass(frozen=True)
class Limits:
    """Per-log resource limits of a local audit worker.

    Attributes:
        timeout_s: wall-clock seconds one log may take (ingest, replay and report).
        memory_mb: address-space limit of the worker process, MiB (``RLIMIT_AS``).
        max_entries: folder entries the walk looks at, at most (the audit as a whole).
    """

    timeout_s: float = DEFAULT_LOG_TIMEOUT_S
    memory_mb: int = DEFAULT_LOG_MEMORY_MB
    max_entries: int = MAX_ENTRIES

    def validate(self) -> None:
        """Raises: ConfigError: a limit that is not positive."""
        if not self.timeout_s > 0:
            raise ConfigError(f"per-log time limit {self.timeout_s!r} s: expected > 0")
        if self.memory_mb < 256:
            raise ConfigError(f"per-log memory limit {self.memory_mb} MiB: expected >= 256")
        if self.max_entries < 1:
            raise ConfigError(f"entry limit {self.max_entries}: expected >= 1")


@dataclass(frozen=True)
class AuditJob:
    """One input to audit.

    Attributes:
        path: absolute path of the log, bag folder or trace.
        display: the input as shown in the summary.
        kind: ``log``, ``trace``, ``missing`` or ``refused``.
        name: its output folder name (``logs/NAME``).
        root: the folder this run writes into (the temporary audit folder), absolute.
        options: the replay options (paths absolute).
        generated_at: the audit's one wall-clock field.
        reason: why a ``missing``/``refused`` input is not audited.
    """

    path: str
    display: str
    kind: str
    name: str
    root: str
    options: ReplayOptions
    generated_at: str
    reason: str | None = None


@dataclass(frozen=True)
class AuditRow:
    """One row of ``summary.json`` / ``summary.csv`` (error rows hold None where nothing is known)."""

    name: str
    source: str
    kind: str
    status: str = "error"
    format: str | None = None
    error: str | None = None
    verdict: str | None = None
    attacked: bool | None = None
    headline: str | None = None
    v2x_detected: list[int] | None = None
    v2i_isolated: list[int] | None = None
    v2v_only: list[int] | None = None
    first_detection_s: float | None = None
    corroborated: list[int] | None = None
    evidence_without_detection: list[int] | None = None
    n_vehicles: int | None = None
    duration_s: float | None = None
    warnings: int | None = None
    source_sha256: str | None = None
    outputs: dict[str, str] = field(default_factory=dict)
    integrity: str | None = None
    readable_percent: float | None = None
    messages_lost: int | None = None
    rows_damaged: int | None = None
    unread_bytes: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> AuditRow:
        return cls(**{f.name: doc[f.name] for f in fields(cls) if f.name in doc})


def absolute_options(options: ReplayOptions) -> ReplayOptions:
    """The options with their files as absolute paths (workers run in the audit folder)."""
    return replace(options, gains=None if options.gains is None else Path(os.path.abspath(options.gains)),
                   thresholds=None if options.thresholds is None else Path(os.path.abspath(options.thresholds)),
                   model=None if options.model is None else Path(os.path.abspath(options.model)))


def make_jobs(candidates: Sequence[Candidate], names: Sequence[str], root: Path, options: ReplayOptions,
              generated_at: str) -> list[AuditJob]:
    """One job per candidate, writing into ``root/logs/NAME``."""
    opts = absolute_options(options)
    return [AuditJob(os.path.abspath(c.path), c.display, c.kind, name, os.path.abspath(root), opts,
                     generated_at, c.reason)
            for c, name in zip(candidates, names, strict=True)]


def audit_one(job: AuditJob) -> AuditRow:
    """Ingest (if a log), replay and report one input; never raises.

    Outputs go to ``logs/NAME`` under ``job.root``; paths recorded in them are relative
    to the audit folder when the worker runs inside it.
    """
    from forensic.app.pipeline import relative_outputs, run_log

    base = AuditRow(name=job.name, source=job.display, kind=job.kind)
    try:
        if job.kind in ("missing", "refused"):
            raise ConfigError(f"{job.display}: {job.reason}")
        root = Path(job.root)
        out = Path("logs") / job.name if Path.cwd() == root else root / "logs" / job.name
        result = run_log(Path(job.path), job.kind, job.options, out, job.generated_at)
        s = result.incidents["summary"]
        t = result.incidents["trace"]
        integ = result.incidents.get("integrity") or {}
        return replace(
            base, status="ok", format=result.format, verdict=str(result.verdict), attacked=result.verdict.attacked,
            headline=s["headline"], v2x_detected=result.findings["summary"]["v2x_detected"],
            v2i_isolated=s["v2i"], v2v_only=s["v2v"], first_detection_s=s["first_detection_s"],
            corroborated=s["corroborated"], evidence_without_detection=s["evidence_without_detection"],
            n_vehicles=t["n_vehicles"], duration_s=t["duration_s"], warnings=t["warnings"],
            source_sha256=result.source_sha256, outputs=relative_outputs(result, root if out.is_absolute()
                                                                         else Path(".")),
            integrity=integ.get("status"), readable_percent=integ.get("readable_percent"),
            messages_lost=integ.get("messages_lost"), rows_damaged=integ.get("rows_damaged"),
            unread_bytes=integ.get("unread_bytes"))
    except ForensicError as err:
        error = str(err)
    except MemoryError:
        error = "ran out of memory (the per-log memory limit, --log-memory)"
    except ImportError as err:
        error = f"ingester registry unavailable ({type(err).__name__}: {err})"
    except Exception as err:  # one bad log never stops the audit
        error = f"internal error while auditing {job.display}: {type(err).__name__}: {err}"
    if job.path != job.display:
        error = error.replace(job.path, job.display)
    if job.display not in error:
        error = f"{job.display}: {error}"
    return replace(base, error=one_line(error))


def one_line(text: str) -> str:
    """A message on one line (newlines and runs of spaces collapsed)."""
    return re.sub(r"\s+", " ", text).strip()


# ---- local workers: long-lived processes, one log at a time each, with limits ------------


#: Modules the fork server imports once, so that each worker starts with them loaded. The
#: scipy modules the replay imports at their first use (off the import path of a single
#: `forensic replay`, docs/observer-bank.md "Whole-process path, session 7") are among them:
#: a worker's first log would otherwise pay 0.5-1 s of imports inside its time limit.
PRELOAD = ["forensic.app.audit", "forensic.app.pipeline", "forensic.findings", "forensic.replay", "forensic.trace",
           "ingest.registry", *INGESTER_MODULES, "reports.incidents", "reports.html", "reports.sources",
           "forensic.control_residual", "scipy.linalg", "scipy.signal", "scipy.integrate", "scipy.optimize",
           "scipy.special"]


def _mp_context() -> multiprocessing.context.ForkServerContext | multiprocessing.context.SpawnContext:
    """``forkserver`` where available (a clean, preloaded server forks the workers; forking the
    CLI process itself, with its threads, is unsafe with polars), ``spawn`` elsewhere."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")


def _serve(memory_mb: int, conn: multiprocessing.connection.Connection) -> None:
    """Body of a long-lived worker process: limits once, then logs one at a time.

    Receives :class:`AuditJob` values on ``conn`` and answers each with its row (JSON);
    ``None`` ends it. The imports, the compiled kernel's load and the discretisations the
    bank tabulates are paid once per worker, not once per log.
    """
    import resource

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops its workers itself
    limit = int(memory_mb) * 1024 * 1024
    with suppress(ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if job is None:
            return
        with suppress(OSError):
            os.chdir(job.root)
        row = audit_one(job)
        try:
            conn.send(row.to_json())
        except OSError:  # the parent stopped (a signal): nobody to tell
            return


@dataclass
class _Worker:
    """A worker process and the job it is running (None: idle)."""

    process: multiprocessing.process.BaseProcess
    conn: multiprocessing.connection.Connection
    job: int | None = None
    deadline: float = 0.0


_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


class Interrupted(Exception):  # noqa: N818 - a signal, not an error
    """SIGINT or SIGTERM arrived; every worker has been stopped."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Turn SIGINT and SIGTERM into :class:`Interrupted` while the block runs."""

    def handler(signum: int, frame: FrameType | None) -> None:
        raise Interrupted(signum)

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_local(jobs: Sequence[AuditJob], workers: int, limits: Limits,
              on_done: Callable[[AuditRow], None] | None = None) -> list[AuditRow]:
    """Run the jobs on at most ``workers`` long-lived worker processes, one log at a time
    each; rows in job order.

    A log that exceeds the time limit has its worker killed, one that crashes its worker (or
    hits the memory limit hard) loses that worker: either becomes an error row naming the
    log, and a fresh worker takes the next log.

    Raises:
        Interrupted: SIGINT/SIGTERM (all workers are stopped first).
    """
    ctx = _mp_context()
    rows: list[AuditRow | None] = [None] * len(jobs)
    pending = list(range(len(jobs)))[::-1]
    pool: list[_Worker] = []

    def finish(k: int, row: AuditRow) -> None:
        rows[k] = row
        if on_done is not None:
            on_done(row)

    def failed(job: AuditJob, error: str) -> AuditRow:
        return AuditRow(name=job.name, source=job.display, kind=job.kind, error=f"{job.display}: {error}")

    def retire(w: _Worker, kill: bool) -> None:
        if kill:
            w.process.kill()
        w.process.join()
        w.conn.close()
        pool.remove(w)

    def start_worker() -> _Worker:
        # A signal between start() and append() would orphan the worker: hold it until the
        # worker is on the list (it is then delivered, and every worker stopped).
        signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            here, there = ctx.Pipe(duplex=True)
            proc = ctx.Process(target=_serve, args=(limits.memory_mb, there), daemon=True)
            proc.start()
            there.close()
            w = _Worker(proc, here)
            pool.append(w)
            return w
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)

    with stop_on_signals():
        try:
            while pending or any(w.job is not None for w in pool):
                while pending:
                    idle = [w for w in pool if w.job is None]
                    if not idle and len(pool) >= workers:
                        break
                    k = pending.pop()
                    w = idle[0] if idle else start_worker()
                    try:
                        w.conn.send(jobs[k])
                    except OSError:  # it died while idle: a fresh one takes the job
                        retire(w, kill=True)
                        pending.append(k)
                        continue
                    w.job, w.deadline = k, time.monotonic() + limits.timeout_s
                busy = [w for w in pool if w.job is not None]
                if not busy:
                    continue
                wait_s = max(0.0, min(w.deadline for w in busy) - time.monotonic())
                multiprocessing.connection.wait([w.conn for w in busy] + [w.process.sentinel for w in busy],
                                                timeout=min(wait_s, 1.0))
                for w in busy:
                    assert w.job is not None
                    k, job = w.job, jobs[w.job]
                    if w.conn.poll():
                        try:
                            row = AuditRow.from_json(w.conn.recv())
                        except (EOFError, OSError):
                            retire(w, kill=True)
                            finish(k, failed(job, "the worker process died while auditing this log"))
                            continue
                        w.job = None
                        finish(k, row)
                    elif not w.process.is_alive():
                        code = w.process.exitcode
                        retire(w, kill=False)
                        finish(k, failed(job, f"the worker process died while auditing this log (exit code "
                                              f"{code}; a crash in a reader library or the memory limit of "
                                              f"{limits.memory_mb} MiB)"))
                    elif time.monotonic() > w.deadline:
                        retire(w, kill=True)
                        finish(k, failed(job, f"exceeded the per-log time limit of {limits.timeout_s:g} s; "
                                              "stopped"))
            for w in pool:  # done: let each worker end by itself
                with suppress(OSError):
                    w.conn.send(None)
            for w in list(pool):
                w.process.join(timeout=5)
                retire(w, kill=w.process.is_alive())
        finally:
            for w in pool:
                w.process.kill()
            for w in list(pool):
                retire(w, kill=False)
    return [r for r in rows if r is not None]


# ---- Dask cluster ------------------------------------------------------------------------


def _probe(scheduler: str) -> None:
    """Fail fast on a refused ``tcp://HOST:PORT`` (the Dask client would retry until its timeout).

    Raises:
        ConfigError: the address refuses connections.
    """
    m = re.fullmatch(r"tcp://\[?([^\]/]+?)\]?:(\d+)/?", scheduler)
    if m is None:
        return
    try:
        socket.create_connection((m.group(1), int(m.group(2))), timeout=5).close()
    except OSError as err:
        raise ConfigError(f"scheduler {scheduler}: cannot connect ({err.strerror or err})") from None


def run_cluster(jobs: Sequence[AuditJob], scheduler: str,
                on_done: Callable[[AuditRow], None] | None = None) -> list[AuditRow]:
    """Run the jobs on a Dask cluster's executor; rows in job order.

    Raises:
        ConfigError: the scheduler cannot be reached or distributed is not installed.
        Interrupted: SIGINT/SIGTERM (the client is closed first).
    """
    try:
        import distributed
    except ImportError as err:
        raise ConfigError(f"a Dask scheduler needs dask distributed ({err})") from None
    _probe(scheduler)
    try:
        client = distributed.Client(scheduler, timeout="10s")  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError, ValueError) as err:
        raise ConfigError(f"scheduler {scheduler}: cannot connect ({type(err).__name__}: {err})") from None
    executor = client.get_executor()  # type: ignore[no-untyped-call]
    rows: list[AuditRow | None] = [None] * len(jobs)
    futures: dict[Future[AuditRow], int] = {}
    with stop_on_signals():
        try:
            futures = {executor.submit(audit_one, job): k for k, job in enumerate(jobs)}
            for fut in as_completed(futures):
                k = futures[fut]
                try:
                    row = fut.result()
                except Exception as err:  # a cluster-side failure (worker killed, lost connection)
                    job = jobs[k]
                    row = AuditRow(name=job.name, source=job.display, kind=job.kind,
                                   error=one_line(f"{job.display}: worker failed: {type(err).__name__}: {err}"))
                rows[k] = row
                if on_done is not None:
                    on_done(row)
        finally:
            for fut in futures:
                fut.cancel()
            executor.shutdown(wait=False)
            client.close()  # type: ignore[no-untyped-call]
    return [r for r in rows if r is not None]


def exit_code(rows: Sequence[AuditRow], fail_on_findings: bool) -> int:
    """The audit's exit code (docs/reports.md): 3 when no input could be audited; else 1 when
    ``fail_on_findings`` and any audited log's verdict is ``attack``; else 0."""
    from forensic.verdict import Verdict

    ok = [r for r in rows if r.status == "ok"]
    if not ok:
        return 3
    return max(Verdict(r.verdict or "none").exit_code(fail_on_findings) for r in ok)
