"""Ingester ``j2735-json``: BSMs as USDOT ODE JSON lines (connected-vehicle pilot data), one file per vehicle.

Each line is one ODE record ``{"metadata": {...}, "payload": {"data": {"coreData": {...}}}}``
(schema-bsm, schemaVersion 8; docs/ingest.md, "J2735 BSM"). A file is one vehicle's OBU
log: records with ``recordType`` ``bsmTx`` (or ``bsmSource`` ``EV``) are the vehicle's own
BSMs and give its state; ``rxMsg`` (``bsmSource`` ``RV``) are BSMs it received. Files may be gzip-compressed (``.jsonl.gz``). Time is
``metadata.recordGeneratedAt`` (ISO 8601, the logging unit's clock), else ``odeReceivedAt``.

ODE values are already SI (``speed`` m/s, ``accelSet.accelLong`` m/s^2, ``position`` deg,
``size`` cm); an unavailable value is ``null`` or left out, and is counted ``unavailable``
(never read as 0). ``msgCnt`` (0..127) is the sequence number, ``id`` the rotating TemporaryID.
"""

from __future__ import annotations

import gzip
import json
import re
import zlib
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

from forensic.errors import IngestError
from forensic.trace import Trace
from forensic.trace_values import NS_PER_S
from ingest.carma import expand
from ingest.registry import Ingester, IngestOptions, read_head, register
from ingest.v2x_common import WarningLog
from ingest.v2x_vehicle import (
    MISSING,
    FieldError,
    RawCollector,
    V2VRecord,
    as_float,
    as_int,
    folder_holds_a_log,
    get,
    id_hex,
    need,
)

_TOPIC = "ode"
_GZIP_MAGIC = b"\x1f\x8b"
_ISO = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d{1,9})?(Z|[+-]\d\d:\d\d)$")


def iso_ns(text: Any) -> int:
    """An ISO 8601 time with zone (``2017-11-11T03:40:27.497Z``) -> UNIX ns (exact to the digit given).

    Raises:
        FieldError: not such a string.
    """
    if not isinstance(text, str) or not _ISO.match(text.strip()):
        raise FieldError(f"time: expected ISO 8601 with a zone, got {str(text)[:40]!r}")
    s = text.strip()
    frac = 0
    m = re.search(r"\.(\d{1,9})", s)
    if m:
        frac = int(m.group(1).ljust(9, "0"))
        s = s[:m.start()] + s[m.end():]
    dt = datetime.fromisoformat(s.replace("Z", "+00:00"))
    return int(dt.timestamp()) * NS_PER_S + frac


def _opt(obj: Any, path: str, what: str) -> float | None:
    value = get(obj, path)
    if value is MISSING or value is None:
        return None
    return as_float(value, what)


def parse_record(col: RawCollector, n: int, rec: Any, location: str) -> None:
    """One ODE BSM record -> a sent or received V2V record (and own state for sent ones).

    Raises:
        FieldError: a required field is missing or of the wrong type.
    """
    meta = need(rec, "metadata")
    kind = get(meta, "recordType")
    source = get(meta, "bsmSource")
    stamp = get(meta, "recordGeneratedAt")
    t_ns = iso_ns(stamp if stamp not in (MISSING, None) else need(meta, "odeReceivedAt"))
    core = need(rec, "payload.data.coreData")
    sent = kind == "bsmTx" or (kind != "rxMsg" and source == "EV")
    if kind not in ("bsmTx", "rxMsg") and source not in ("EV", "RV"):
        raise FieldError(f"metadata.recordType {kind!r} / bsmSource {source!r}: not a sent or received BSM")
    count = as_int(need(core, "msgCnt"), "coreData.msgCnt")
    if not 0 <= count <= 127:
        raise FieldError(f"coreData.msgCnt: expected 0..127, got {count}")
    bsm_id = id_hex(need(core, "id"))
    sec = get(core, "secMark")
    sec_ms = None if sec in (MISSING, None) else as_int(sec, "coreData.secMark")
    if sec_ms is not None and not 0 <= sec_ms <= 60999:
        sec_ms = None
    speed = _opt(core, "speed", "coreData.speed")
    accel = _opt(core, "accelSet.accelLong", "coreData.accelSet.accelLong")
    lat = _opt(core, "position.latitude", "coreData.position.latitude")
    lon = _opt(core, "position.longitude", "coreData.position.longitude")
    topic = f"{_TOPIC} {'bsmTx' if sent else 'rxMsg'}"
    for name, value in (("bsm.speed", speed), ("bsm.accelSet.accelLong", accel), ("bsm.secMark", sec_ms),
                        ("bsm.position", lat if lon is not None else None)):
        if value is None:
            col.unavailable(topic, n, t_ns, name)
    v = V2VRecord("bsm", "sent" if sent else "received", t_ns, topic, n, bsm_id, ("bsm", bsm_id, count, sec_ms),
                  seq=count, speed_mps=speed, accel_mps2=accel, lat_deg=lat, lon_deg=lon, sender_time_ms=sec_ms,
                  bsm_id=bsm_id)
    log = col.log
    col.keep()
    if not sent:
        log.received.append(v)
        return
    log.own_bsm_ids[bsm_id] += 1
    log.sent.append(v)
    if speed is not None:
        log.speed.topic = topic
        log.speed.add(t_ns, speed)
    if accel is not None:
        log.accel.add(t_ns, accel)
    if lat is not None and lon is not None:
        log.lat.add(t_ns, lat)
        log.lon.add(t_ns, lon)


def read_ode_lines(path: Path, col: RawCollector) -> None:
    """Read one ODE JSON-lines file into ``col``; a line that is not a BSM record is rejected and located.

    Raises:
        IngestError: the file cannot be read; a malformed line under ``--strict``.
    """
    offset = 0
    try:
        with open(path, "rb") as probe:
            gz = probe.read(2) == _GZIP_MAGIC
        handle = gzip.open(path, "rb") if gz else open(path, "rb")  # noqa: SIM115 - closed by the with below
    except OSError as err:
        raise IngestError(f"{path}: cannot open ({err.strerror or err})") from None
    col.integrity(0, "json lines" + (" in gzip (CRC-32 of the whole stream checked at its end)" if gz else "")
                  + ": the records carry no checksums")
    n = 0
    with handle:
        for lineno, raw in _lines(handle, path):
            start = offset
            offset += len(raw)
            if not raw.strip():
                continue
            col.log.file.read += 1
            where = f"line {lineno} (byte offset {start})"
            try:
                rec = json.loads(raw)
                parse_record(col, n, rec, where)
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                if col.strict:
                    raise IngestError(f"{path}: {where}: not JSON ({err}) ({col.strict_name})") from None
                col.log.file.rejected["undecodable"] += 1
                col.warnings.add(str(path), where, f"not JSON ({err}); line rejected", key="undecodable",
                                 code="undecodable")
            except FieldError as err:
                _malformed(col, path, where, str(err))
            n += 1


def _lines(handle: Any, path: Path) -> Any:
    """(line number, bytes) of a file; a damaged gzip stream is an error naming the line reached."""
    lineno = 0
    try:
        for raw in handle:
            lineno += 1
            yield lineno, raw
    except (OSError, EOFError, zlib.error) as err:
        raise IngestError(f"{path}: after line {lineno}: damaged gzip stream ({err})") from None


def _malformed(col: RawCollector, path: Path, where: str, text: str) -> None:
    col.log.file.rejected["malformed"] += 1
    if col.strict:
        raise IngestError(f"{path}: {where}: {text} ({col.strict_name})")
    col.warnings.add(str(path), where, f"{text}; line rejected", key="malformed", code="malformed")


def is_ode_bsm(head: bytes) -> bool:
    """The first non-blank line (of the file, or of its gzip stream) is an ODE record with a BSM payload."""
    if head.startswith(_GZIP_MAGIC):
        try:
            head = zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(head, 65536)
        except zlib.error:
            return False
    line = head.lstrip().split(b"\n", 1)[0]
    return line.startswith(b"{") and b'"metadata"' in line and b"coreData" in line


def _accept(path: Path) -> bool:
    return path.is_file() and is_ode_bsm(read_head(path))


class J2735JsonIngester(Ingester):
    """USDOT ODE BSM JSON lines, one file per vehicle."""

    name = "j2735-json"
    description = "SAE J2735 BSMs as USDOT ODE JSON lines, one file per vehicle"
    per_vehicle = True

    def sniff(self, path: Path, head: bytes) -> bool:
        in_folder = folder_holds_a_log(path, _accept, ros2_bag_is_one_log=False)
        return is_ode_bsm(head) if in_folder is None else in_folder

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read per-vehicle ODE BSM logs into one trace.

        Raises:
            IngestError: naming the file and the place.
        """
        from ingest.v2x_platoon import build_platoon_trace

        warnings = WarningLog()
        logs = []
        for p in expand(paths, _accept):
            if not p.is_file():
                raise IngestError(f"{p}: no such file")
            col = RawCollector(lambda _t: None, "ingest.j2735_json", p, warnings, options.strict, options.name("strict"))
            read_ode_lines(p, col)
            if not col.log.speed.t_ns:
                raise IngestError(f"{p}: no own BSM (recordType bsmTx / bsmSource EV) with a speed: the vehicle's "
                                  "own state is unknown")
            logs.append(col.log)
        return build_platoon_trace(self.name, logs, warnings, options, list(paths))


register(J2735JsonIngester())

__all__ = ["J2735JsonIngester", "iso_ns", "parse_record", "read_ode_lines"]
