"""Finding the inputs of an audit: logs, ROS 2 bag folders and traces under some paths.

Inputs are found in files and folders recursively, in sorted order:

- ``*.parquet`` with ``forensic.trace`` metadata: a trace, replayed as is;
- a folder holding ``metadata.yaml``: a ROS 2 bag, one log;
- a folder of per-vehicle V2X logs (CARMA bags, CAM logs, ODE BSM files): one recording;
- any other regular file: a log for the ingester registry (``--format auto`` sniffing); a
  file no ingester recognises is listed with its error.

The walk follows no symbolic link to a folder (so no link cycle can make it loop), reads
regular files only (a link to a regular file is read once, by its target), and lists every
entry it does not audit with its reason: hidden entries, the output folder's contents,
documents and images (:data:`SKIP_SUFFIXES`), the tool's own outputs, FIFOs, devices and
sockets, broken or looping links, and, inside folders, reference drives (NGSIM tables, EPA
cycles: :data:`REFERENCE_FORMATS`), which have no V2X channels to audit.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from forensic.errors import ForensicError

#: File suffixes that are never logs (documentation, images, reports).
SKIP_SUFFIXES = frozenset({
    ".md", ".rst", ".html", ".htm", ".pdf", ".png", ".jpg", ".jpeg", ".gif", ".svg",  # documents, images
    ".py", ".sh", ".toml", ".yaml", ".yml", ".ini", ".cfg", ".msg", ".j2", ".css", ".js",  # code, configuration
})

#: Ingester formats that hold reference drives (trajectories, drive cycles), not V2X logs.
REFERENCE_FORMATS = frozenset({"ngsim", "epa"})

#: The longest slug in an output name (the hash suffix comes on top).
MAX_NAME = 80

#: Entries examined at most by one audit's walk (``--max-entries``).
MAX_ENTRIES = 1_000_000

Kind = Literal["log", "trace", "missing", "refused"]

#: Why an entry inside the output folder is not audited.
OUT_REASON = ("inside the --out folder (outputs are not re-audited; the audit never writes over it); move it "
              "out of the output folder to audit it")


@dataclass(frozen=True)
class Candidate:
    """One input to audit.

    Attributes:
        path: the file, or the ROS 2 bag folder (as found).
        display: the path as shown in the summary (as found from the given PATH).
        rel: its path relative to the PATH it was found under (the name's source).
        kind: ``trace`` (a forensic trace), ``log`` (for the ingesters), ``missing`` (a
            given PATH that does not exist) or ``refused`` (a given PATH that is not a
            regular file or folder); the last two become error rows.
        reason: why a ``missing`` or ``refused`` input cannot be audited.
    """

    path: Path
    display: str
    rel: str
    kind: Kind
    reason: str | None = None

    @property
    def resolved(self) -> str:
        """The resolved absolute path (the identity of the input)."""
        return os.path.realpath(self.path)


@dataclass(frozen=True)
class Skipped:
    """An entry found and not audited, with why."""

    path: str
    reason: str

    def to_json(self) -> dict[str, str]:
        return {"path": self.path, "reason": self.reason}


def _parquet_kind(path: Path) -> str | None:
    import pyarrow.parquet as pq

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


def classify(path: Path) -> Literal["trace", "log"] | None:
    """``trace``, ``log``, or None (not a log: a document or the tool's own output) for a regular file."""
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


def reference_format(path: Path) -> str | None:
    """The format name if ``path`` sniffs as a reference drive (NGSIM table, EPA cycle)."""
    from ingest.registry import load_all, read_head

    try:
        head = read_head(path)
        hits = [name for name, ing in load_all().items() if ing.sniff(path, head)]
    except ForensicError:
        return None
    return hits[0] if len(hits) == 1 and hits[0] in REFERENCE_FORMATS else None


def _file_type(path: Path) -> str | None:
    """None for a regular file (after links), else why it is not read."""
    try:
        mode = os.stat(path).st_mode
    except OSError as err:
        return f"broken or looping symbolic link ({err.strerror})" if os.path.islink(path) else str(err.strerror)
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISFIFO(mode):
        return "not a regular file (a FIFO); never read"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "not a regular file (a device); never read"
    if stat.S_ISSOCK(mode):
        return "not a regular file (a socket); never read"
    return "not a regular file; never read"


def _is_bag(folder: Path) -> bool:
    """A ROS 2 bag folder, or a folder of per-vehicle V2X logs of one drive (CARMA bags, CAM
    logs, ODE BSM files): each is one log."""
    return (folder / "metadata.yaml").is_file() or _per_vehicle_recording(folder)


def _plain_folder(folder: Path) -> bool:
    """Whether every entry of a folder is a regular file or a folder (no link, FIFO, device or
    socket): only such a folder is handed to the ingesters' sniffers, which open its files."""
    try:
        with os.scandir(folder) as entries:
            return all(e.is_file(follow_symlinks=False) or e.is_dir(follow_symlinks=False) for e in entries)
    except OSError:
        return False


def _per_vehicle_recording(folder: Path) -> bool:
    from ingest.registry import per_vehicle_format

    if not _plain_folder(folder):
        return False  # walked instead: its odd entries are listed with their reasons
    try:
        return per_vehicle_format(folder) is not None
    except ForensicError:
        return False


def discover(paths: Sequence[Path], out_dir: Path,
             max_entries: int = MAX_ENTRIES) -> tuple[list[Candidate], list[Skipped]]:
    """Find the inputs under ``paths``, looking at ``max_entries`` folder entries at most (the
    rest is listed as not searched).

    Returns:
        ``(candidates sorted by display path, skipped entries sorted by path)``.
    """
    out_res = os.path.realpath(out_dir)
    found: dict[str, Candidate] = {}
    skipped: list[Skipped] = []
    budget = [max_entries]

    def add(c: Candidate) -> None:
        found.setdefault(c.resolved, c)

    def inside_out(p: Path) -> bool:
        r = os.path.realpath(p)
        return r == out_res or r.startswith(out_res + os.sep)

    def file_entry(entry: Path, display: str, rel: str, in_folder: bool) -> None:
        why = _file_type(entry)
        if why is not None:
            skipped.append(Skipped(display, why))
            return
        kind = classify(entry)
        if kind is None:
            skipped.append(Skipped(display, "not a log (document, code, image or forensic output)"))
            return
        reference = reference_format(entry) if kind == "log" and in_folder else None
        if reference is not None:
            skipped.append(Skipped(display, f"reference drive ({reference}): no V2X channels to audit; ingest "
                                            "it with `forensic ingest` and use it as `forensic simulate --profile`"))
            return
        add(Candidate(entry, display, rel, kind))

    def list_inside_out(entry: Path) -> None:
        """List the files of the output folder one by one (never audited, never followed)."""
        if entry.is_dir() and not entry.is_symlink():
            try:
                inner = sorted(os.scandir(entry), key=lambda e: e.name)
            except OSError:
                inner = []
            for e in inner:
                budget[0] -= 1
                if budget[0] >= 0:
                    list_inside_out(Path(e.path))
            return
        skipped.append(Skipped(entry.as_posix(), OUT_REASON))

    def walk(folder: Path, root: Path) -> None:
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as err:
            skipped.append(Skipped(folder.as_posix(), f"folder not readable ({err.strerror})"))
            return
        for e in entries:
            budget[0] -= 1
            if budget[0] < 0:
                skipped.append(Skipped(folder.as_posix(), f"more than {max_entries} entries: the rest not searched"))
                return
            entry = Path(e.path)
            display = entry.as_posix()
            rel = entry.relative_to(root).as_posix()
            if e.name.startswith("."):
                skipped.append(Skipped(display, "hidden entry (not searched)"))
            elif inside_out(entry):
                list_inside_out(entry)
            elif e.is_symlink() and os.path.isdir(entry):  # isdir never raises (a looping link is False)
                skipped.append(Skipped(display, "symbolic link to a folder (not followed)"))
            elif e.is_dir(follow_symlinks=False):
                if _is_bag(entry):
                    add(Candidate(entry, display, rel, "log"))
                else:
                    walk(entry, root)
            else:
                file_entry(entry, display, rel, in_folder=True)

    for given in paths:
        p = Path(given)
        if not os.path.lexists(p):
            add(Candidate(p, p.as_posix(), p.name or p.as_posix(), "missing", "no such file or folder"))
        elif p.is_dir():
            if _is_bag(p):
                add(Candidate(p, p.as_posix(), p.resolve().name, "log"))
            else:
                walk(p, p)
        else:
            why = _file_type(p)
            if why is not None:
                add(Candidate(p, p.as_posix(), p.name, "refused", why))
            else:
                add(Candidate(p, p.as_posix(), p.name, classify(p) or "log"))
    return (sorted(found.values(), key=lambda c: (c.display, c.rel)),
            sorted(skipped, key=lambda s: (s.path, s.reason)))


def slug(rel: str) -> str:
    """A file-system-safe name for a relative path: ``a/b c.mcap`` -> ``a__b_c.mcap``."""
    parts = [re.sub(r"[^A-Za-z0-9._-]+", "_", part).strip("._") or "_" for part in rel.split("/")]
    return "__".join(parts)


def output_names(candidates: Sequence[Candidate]) -> list[str]:
    """Output folder names that cannot collide, one per candidate (in order).

    The slug of the relative path (shortened to :data:`MAX_NAME`), a dash and 8 hex digits
    of the sha256 of the resolved input path; candidates are distinct resolved paths, and a
    (practically impossible) clash of the short hashes, ignoring case, lengthens them.
    """
    for width in (8, 16, 64):
        names = [f"{slug(c.rel)[:MAX_NAME]}-{hashlib.sha256(c.resolved.encode('utf-8')).hexdigest()[:width]}"
                 for c in candidates]
        if len({n.lower() for n in names}) == len(names):
            return names
    raise RuntimeError("two inputs resolve to the same path")  # candidates are keyed by resolved path
