"""What a report reads: the findings, the residual series beside them and the trace.

The findings are required. The residual series and the trace are located from the findings
(``residuals.path`` beside the findings file; ``inputs`` entry of role ``trace``), their
sha256 checked against what the findings recorded, and read if possible. A missing,
changed or unreadable companion file is not fatal: it becomes a warning record and the
parts of the report that need it are left out.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow.parquet as pq

from forensic.errors import ForensicError
from forensic.findings import FINDINGS_FORMAT, RESIDUALS_FORMAT, RESIDUALS_KEY, residuals_path_for
from forensic.provenance import dumps_deterministic, sha256_file
from forensic.trace import Trace, read_trace
from forensic.trace_values import Warning as TraceWarning
from reports.errors import ReportError

#: Columns of the residual series the reporter uses (docs/findings-format.md).
RESIDUAL_COLUMNS = ("t_ns", "t_s", "vehicle", "r_c", "psi_m", "v2x_flag", "v2i_flag", "mode_ref", "valid")


@dataclass
class SourceFile:
    """One file a report was built from, and whether it is the one the findings name.

    Attributes:
        role: ``findings``, ``residuals`` or ``trace``.
        path: where it was read from (None if not found).
        sha256: its sha256 (for the findings: the digest of the document without
            ``generated_at``, see docs/reports.md).
        expected_sha256: the sha256 the findings recorded, if any.
        status: ``verified`` (sha256 matches), ``mismatch`` (it differs; used anyway),
            ``unverified`` (nothing recorded to compare with), ``missing``, ``unreadable``,
            ``rejected`` (a trace of other vehicles) or ``digest`` (the findings themselves).
    """

    role: str
    path: str | None
    sha256: str | None
    expected_sha256: str | None
    status: str

    def to_json(self) -> dict[str, Any]:
        return {"role": self.role, "path": self.path, "sha256": self.sha256,
                "expected_sha256": self.expected_sha256, "status": self.status}


@dataclass
class Bundle:
    """Everything a report is built from.

    Attributes:
        findings_path: the findings file.
        findings: the findings document (``forensic.findings/1``).
        residuals: the residual series, or None if missing or unreadable.
        trace: the trace, or None if missing, unreadable or not the one replayed.
        sources: the files read, with their verification status.
        warnings: warning records (``code``, ``source``, ``location``, ``message``, ``count``).
    """

    findings_path: Path
    findings: dict[str, Any]
    residuals: pl.DataFrame | None
    trace: Trace | None
    sources: list[SourceFile] = field(default_factory=list)
    warnings: list[dict[str, Any]] = field(default_factory=list)

    def warn(self, source: str, location: str, message: str, code: str = "input_file") -> None:
        """Record a warning (a :class:`forensic.trace_values.Warning` record)."""
        self.warnings.append(TraceWarning(code, source, location, message).to_json())

    def source(self, role: str) -> SourceFile | None:
        """The source file of a role, if any."""
        return next((s for s in self.sources if s.role == role), None)


def findings_digest(findings: dict[str, Any]) -> str:
    """sha256 of the findings without ``generated_at``, as deterministic JSON.

    Stable across re-runs on the same inputs (the findings file's own hash is not: its
    ``generated_at`` changes). Reproduce it with ``dumps_deterministic`` of the document
    with ``generated_at`` deleted.
    """
    doc = copy.deepcopy(findings)
    doc.pop("generated_at", None)
    return hashlib.sha256(dumps_deterministic(doc).encode("utf-8")).hexdigest()


def read_findings(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a findings document.

    Raises:
        ReportError: missing, not JSON, or not ``forensic.findings/1``.
    """
    p = Path(path)
    if os.path.lexists(p) and _regular_size(p) is None and not p.is_dir():
        raise ReportError(f"{p}: not a regular file (a FIFO, device or socket); never read")
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ReportError(f"{p}: no such findings file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ReportError(f"{p}: cannot read findings ({err})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ReportError(f"{p}: findings are not valid JSON ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != FINDINGS_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ReportError(f"{p}: format is {got!r}, expected {FINDINGS_FORMAT!r}")
    for key in ("vehicles", "summary", "config", "trace"):
        if key not in doc:
            raise ReportError(f"{p}: findings lack the {key!r} section")
    return doc


def load_bundle(findings_path: str | os.PathLike[str], trace_override: str | os.PathLike[str] | None = None,
                read_trace_file: bool = True) -> Bundle:
    """Read findings and locate, verify and read their residual series and trace.

    Args:
        findings_path: a ``forensic.findings/1`` file.
        trace_override: read this trace instead of the one the findings name (its sha256 is
            still compared with the recorded one).
        read_trace_file: False to skip the trace (reports without log evidence).

    Raises:
        ReportError: the findings cannot be read.
    """
    fpath = Path(findings_path)
    findings = read_findings(fpath)
    bundle = Bundle(fpath, findings, None, None)
    bundle.sources.append(SourceFile("findings", str(fpath), findings_digest(findings), None, "digest"))
    _load_residuals(bundle)
    if read_trace_file:
        _load_trace(bundle, trace_override)
    return bundle


def _regular_size(path: Path) -> int | None:
    """The size of a regular file, or None (missing, a folder, FIFO, device or socket)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_size if stat.S_ISREG(st.st_mode) else None


#: A file a findings document names (trace, residual series) is hashed and read only up to this
#: size unless the user names it: a crafted findings file cannot make a report hash a huge or
#: sparse file (a one-day, 12-vehicle, 10 Hz trace is about 0.1 GB).
MAX_NAMED_FILE_BYTES = 4 << 30


def _verify(bundle: Bundle, role: str, path: Path, expected: str | None, expected_size: int | None = None,
            trusted: bool = False) -> SourceFile | None:
    """Check a file the findings name against its recorded size and sha256 *before* it is read.

    A file that is not regular, or whose size or sha256 differs from the record, is not read
    (a warning says why) unless ``trusted`` (the user named it explicitly): then it is used
    with a warning. Returns None when the file must not be read.
    """
    size = _regular_size(path)
    if size is None:
        bundle.sources.append(SourceFile(role, str(path), None, expected, "rejected"))
        bundle.warn(role, str(path), "not a regular file; not read")
        return None
    if expected_size is not None and size != expected_size and not trusted:
        bundle.sources.append(SourceFile(role, str(path), None, expected, "mismatch"))
        bundle.warn(role, str(path), f"size {size} B differs from {expected_size} B recorded in the findings; "
                    "not the replayed file, not read")
        return None
    if size > MAX_NAMED_FILE_BYTES and not trusted:
        bundle.sources.append(SourceFile(role, str(path), None, expected, "rejected"))
        bundle.warn(role, str(path), f"{size} B: larger than the {MAX_NAMED_FILE_BYTES} B a report hashes for a "
                    "file its findings name; not read (name it explicitly to use it)")
        return None
    actual = sha256_file(path)
    if expected is None:
        status = "unverified"
    elif actual == expected:
        status = "verified"
    else:
        status = "mismatch"
        bundle.warn(role, str(path), f"sha256 {actual} differs from {expected} recorded in the findings; "
                    + ("the file changed since the replay (used anyway: named explicitly)" if trusted
                       else "the file changed since the replay; not read"))
        if not trusted:
            bundle.sources.append(SourceFile(role, str(path), actual, expected, status))
            return None
    src = SourceFile(role, str(path), actual, expected, status)
    bundle.sources.append(src)
    return src


def _load_residuals(bundle: Bundle) -> None:
    rec = bundle.findings.get("residuals") or {}
    name = rec.get("path")
    path = bundle.findings_path.with_name(Path(name).name) if name else residuals_path_for(bundle.findings_path)
    if not path.is_file():
        bundle.sources.append(SourceFile("residuals", str(path), None, rec.get("sha256"), "missing"))
        bundle.warn("residuals", str(path), "residual series not found; residual plots and evidence values omitted")
        return
    src = _verify(bundle, "residuals", path, rec.get("sha256"))
    if src is None:
        return
    try:
        meta_raw = (pq.read_metadata(path).metadata or {}).get(RESIDUALS_KEY.encode())
        meta = json.loads(meta_raw) if meta_raw else {}
        if meta.get("format") != RESIDUALS_FORMAT:
            raise ReportError(f"metadata format is {meta.get('format')!r}, expected {RESIDUALS_FORMAT!r}")
        frame = pl.read_parquet(path, glob=False)
        missing = [c for c in RESIDUAL_COLUMNS if c not in frame.columns]
        if missing:
            raise ReportError(f"lacks columns {missing}")
    except Exception as err:  # pyarrow and polars raise several types for damaged files
        src.status = "unreadable"
        bundle.warn("residuals", str(path), f"residual series unreadable ({type(err).__name__}: {err}); omitted")
        return
    bundle.residuals = frame.sort(["vehicle", "t_ns"])


def _trace_candidates(bundle: Bundle, recorded: str) -> list[Path]:
    p = Path(recorded)
    out = [p]
    if not p.is_absolute():
        out.append(bundle.findings_path.parent / p)
    out.append(bundle.findings_path.parent / p.name)
    return out


def _load_trace(bundle: Bundle, override: str | os.PathLike[str] | None) -> None:
    inputs = bundle.findings.get("inputs")
    rec = next((i for i in (inputs if isinstance(inputs, list) else [])
                if isinstance(i, dict) and i.get("role") == "trace" and isinstance(i.get("path"), str)), None)
    expected = rec.get("sha256") if rec else None
    path: Path | None
    if override is not None:
        path = Path(override)
        if not path.is_file():
            raise ReportError(f"`trace` {path}: no such trace file")
    elif rec is None or not rec.get("path"):
        bundle.warn("trace", str(bundle.findings_path), "the findings name no trace; log evidence and "
                    "kinematics plots omitted (pass --trace)")
        return
    else:
        path = next((c for c in _trace_candidates(bundle, str(rec["path"])) if os.path.lexists(c)), None)
        if path is None:
            bundle.sources.append(SourceFile("trace", rec["path"], None, expected, "missing"))
            bundle.warn("trace", rec["path"], "trace not found; log evidence and kinematics plots omitted "
                        "(pass --trace)")
            return
    assert path is not None  # every branch above that found none returned
    size = rec.get("size_bytes") if rec else None
    checked = _verify(bundle, "trace", path, expected, size if isinstance(size, int) else None,
                      trusted=override is not None)
    if checked is None:
        return
    src = checked
    try:
        trace = read_trace(path)
    except ForensicError as err:
        src.status = "unreadable"
        bundle.warn("trace", str(path), f"trace unreadable ({err}); log evidence omitted")
        return
    ids = bundle.findings["trace"].get("vehicle_ids")
    if ids is not None and [str(v) for v in ids] != trace.vehicle_ids:
        src.status = "rejected"
        bundle.warn("trace", str(path), f"trace vehicles {trace.n_vehicles} do not match the findings' "
                    f"{len(ids)}; not the replayed trace, log evidence omitted")
        return
    bundle.trace = trace
