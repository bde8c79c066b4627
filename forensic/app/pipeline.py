"""The one per-log pipeline: (ingest ->) trace -> replay -> findings -> incidents -> report.

``forensic replay``, ``forensic report`` and ``forensic audit`` all call these functions, so
an option means the same in each and an audit gives, per log, the findings ``forensic
replay`` gives with the same :class:`~forensic.app.options.ReplayOptions`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forensic.app.flags import AUDIT_FLAGS, tell
from forensic.app.options import ReplayOptions
from forensic.errors import ConfigError, ForensicError
from forensic.observer import BankConfig
from forensic.trace import Trace, read_trace
from forensic.verdict import Verdict, findings_verdict

#: Files of one log's outputs in an audit (``DIR/logs/NAME/``), by role.
OUTPUT_FILES = {"findings": "findings.json", "residuals": "findings.residuals.parquet",
                "incidents": "incidents.json", "html": "report.html", "trace": "trace.parquet"}


@dataclass(frozen=True)
class Replayed:
    """What :func:`replay_trace` wrote.

    Attributes:
        findings: the findings document (``forensic.findings/1``).
        config: the bank configuration used.
        findings_path: the findings file; the residual series is beside it.
    """

    findings: dict[str, Any]
    config: BankConfig
    findings_path: Path

    @property
    def verdict(self) -> Verdict:
        return findings_verdict(self.findings)


@dataclass(frozen=True)
class LogResult:
    """One log through the whole pipeline.

    Attributes:
        format: the ingester's format name, or ``forensic.trace`` for a trace.
        source_sha256: sha256 of the log file (None for a ROS 2 bag folder).
        findings: the findings document.
        incidents: the incidents document (``forensic.incidents/1``).
        verdict: what the log shows.
        outputs: role (keys of :data:`OUTPUT_FILES`) -> file written.
    """

    format: str
    source_sha256: str | None
    findings: dict[str, Any]
    incidents: dict[str, Any]
    verdict: Verdict
    outputs: dict[str, Path] = field(default_factory=dict)


def replay_trace(trace_path: Path, options: ReplayOptions, findings_out: Path, trace: Trace | None = None,
                 require_mode: bool = False) -> Replayed:
    """Replay a trace file with ``options``; write the findings and the residual series.

    Args:
        trace_path: the trace file (hashed into the findings).
        options: the replay options.
        findings_out: the findings file to write.
        trace: the trace already read from ``trace_path`` (else it is read).
        require_mode: refuse a trace without ``mode_ref`` when no default mode is given
            (the audit: the bank would otherwise run every log in mode 1).

    Raises:
        ConfigError: bad options, or no mode recorded nor given under ``require_mode``.
        TraceFormatError: not a valid trace.
    """
    from concurrent.futures import ThreadPoolExecutor

    from forensic.findings import write_findings
    from forensic.provenance import sha256_file
    from forensic.replay import model_from_meta, model_of, replay

    sha: str | None = None  # the trace's hash, once computed
    if trace is None:  # a trace file: streamed, when the variant and the file allow it
        from forensic.replay_stream import replay_streamed, stream_reason
        from forensic.trace import read_metadata

        meta = read_metadata(trace_path)
        model, model_info = options.platoon_model(model_from_meta(meta, trace_path),
                                                  bool((meta.get("platoon") or {}).get("model")))
        config = options.bank_config(model)
        if stream_reason(config, options.calibration()) is None:
            with ThreadPoolExecutor(max_workers=1) as hasher:
                digest = hasher.submit(sha256_file, trace_path)
                doc = replay_streamed(trace_path, meta, config, options.default_mode(model), options.calibration(),
                                      findings_out, require_mode=require_mode,
                                      extra_inputs=[(role, p) for role, p in options.input_files()],
                                      trace_sha256=digest, model_info=model_info)
                sha = digest.result()
            if doc is not None:
                return Replayed(doc, config, findings_out)
    trace = trace if trace is not None else read_trace(trace_path)
    # The trace's hash (for the findings) is computed beside the replay, once the file has
    # read as a trace: hashlib releases the interpreter while it hashes, so the hash of a
    # long trace costs little wall time of its own.
    with ThreadPoolExecutor(max_workers=1) as hasher:
        hashing = hasher.submit(sha256_file, trace_path) if sha is None else None
        model, model_info = options.platoon_model(model_of(trace),
                                                  bool((trace.meta.get("platoon") or {}).get("model")))
        if require_mode and options.mode is None and trace.frame["mode_ref"].null_count() == trace.frame.height:
            raise ConfigError(f"{trace_path}: no mode_ref in the trace (the infrastructure's mode was not "
                              "recorded) and no default mode given")
        config = options.bank_config(model)
        result = replay(trace, config, options.default_mode(model), calibration=options.calibration())
        doc = write_findings(result, trace, trace_path, findings_out,
                             extra_inputs=[(role, p) for role, p in options.input_files()],
                             trace_sha256=sha if hashing is None else hashing.result(), model_info=model_info)
    return Replayed(doc, config, findings_out)


def build_report(findings_path: Path, trace_override: Path | None = None,
                 generated_at: str | None = None) -> tuple[Any, dict[str, Any]]:
    """Load findings with their residuals and trace (each checked against its recorded size
    and sha256 before it is read) and build the incidents document.

    Returns:
        ``(bundle, incidents)``: the :class:`reports.sources.Bundle` and the document.

    Raises:
        ReportError: the findings cannot be read.
    """
    from reports.incidents import build_incidents
    from reports.sources import load_bundle

    bundle = load_bundle(findings_path, trace_override)
    return bundle, build_incidents(bundle, generated_at=generated_at)


def run_log(path: Path, kind: str, options: ReplayOptions, out_dir: Path,
            generated_at: str, index_href: str | None = "../../index.html") -> LogResult:
    """Ingest (a log) or read (a trace), replay and report one input into ``out_dir``.

    Args:
        path: the log file, ROS 2 bag folder, or trace.
        kind: ``log`` or ``trace``.
        options: the replay options.
        out_dir: a folder this run created; the files of :data:`OUTPUT_FILES` go there.
        generated_at: the one wall-clock field of the documents.
        index_href: link from the report back to the audit index.

    Raises:
        ForensicError: the input cannot be ingested or replayed (the message names it; a
            setting it names is told as the flag of ``forensic ingest`` or ``forensic replay``,
            :data:`forensic.app.flags.AUDIT_FLAGS`).
    """
    try:
        return _run_log(path, kind, options, out_dir, generated_at, index_href)
    except ForensicError as err:
        told = tell(err, AUDIT_FLAGS)
        if told is None:
            raise
        raise told from None


def _run_log(path: Path, kind: str, options: ReplayOptions, out_dir: Path,
             generated_at: str, index_href: str | None) -> LogResult:
    from forensic.provenance import dumps_deterministic, sha256_file
    from forensic.trace import write_trace
    from reports.html import render_report, write_text

    out_dir.mkdir(parents=True, exist_ok=True)
    if kind == "trace":
        fmt = "forensic.trace"
        trace_path = path
        trace = read_trace(trace_path)
    else:
        from ingest.registry import IngestOptions, detect_format, ingest_sources

        fmt = detect_format(path)
        ingested = ingest_sources([path], fmt, IngestOptions())
        trace_path = write_trace(ingested, out_dir / OUTPUT_FILES["trace"])
        trace = read_trace(trace_path)
    source_sha = sha256_file(path) if path.is_file() else None
    replayed = replay_trace(trace_path, options, out_dir / OUTPUT_FILES["findings"], trace=trace,
                            require_mode=True)
    bundle, doc = build_report(replayed.findings_path, generated_at=generated_at)
    write_text(dumps_deterministic(doc), out_dir / OUTPUT_FILES["incidents"])
    write_text(render_report(bundle, doc, index_href=index_href), out_dir / OUTPUT_FILES["html"])
    outputs = {role: out_dir / name for role, name in OUTPUT_FILES.items() if (out_dir / name).is_file()}
    return LogResult(fmt, source_sha, replayed.findings, doc, findings_verdict(replayed.findings),
                     dict(sorted(outputs.items())))


def relative_outputs(result: LogResult, root: Path) -> dict[str, str]:
    """The outputs of a log as paths relative to the audit folder (POSIX separators)."""
    return {role: Path(os.path.relpath(p, root)).as_posix() for role, p in result.outputs.items()}
