"""Ingesters ``ros2bag`` (sqlite3 or MCAP storage folders) and ``ros1bag`` (``.bag``).

ROS 1 bags are read by :class:`ingest.ros1_reader.Ros1Reader` (chunks trusted over the
index, damage salvaged and counted). ROS 2 bag folders are read with rosbags' ``AnyReader``
after checks: the folder holds regular files only (no FIFO, device, or link leaving it),
every storage file passes its integrity check, message definitions are within the limits,
and zstd file compression is inflated by this module into a temporary folder within the
ingest's decompression budget. Message types come from the definitions stored in the bag;
types the bag does not define are taken from a user's ``--msg-dir``, then from the shipped
``forensic_msgs`` and the standard ROS 2 types (:mod:`ingest.ros_types`). A type found
nowhere is an :class:`~forensic.errors.IngestError` naming it. ROS 2 bags are not salvaged:
a damaged one is an IngestError that says what failed (for an MCAP-storage bag, the
``mcap`` ingester can salvage the intact chunks of its ``.mcap`` file).
"""

from __future__ import annotations

import hashlib
import sqlite3
import tempfile
from collections import Counter
from collections.abc import Sequence
from contextlib import ExitStack, closing
from pathlib import Path
from typing import Any

import yaml  # type: ignore[import-untyped]
from rosbags.highlevel import AnyReader

from forensic import __version__
from forensic.errors import IngestError
from forensic.provenance import input_record, sha256_file
from forensic.trace import Trace
from ingest.files import bag_folder_files, check_input, open_regular
from ingest.inflate import InflateError, inflate_zstd_file
from ingest.limits import Budget, Limits
from ingest.mcap_decode import describe
from ingest.mcap_log import MAGIC as MCAP_MAGIC
from ingest.mcap_log import read_mcap
from ingest.registry import Ingester, IngestOptions, register
from ingest.ros1_reader import Ros1Reader
from ingest.ros_types import complete_from, fallback_typestore
from ingest.v2x_assemble import build_trace
from ingest.v2x_common import KINDS, Collector, TopicMap, convention_topic_map, load_topic_map

ROS1_MAGIC = b"#ROSBAG V2.0"
#: A bag's metadata.yaml is a few kB; larger ones are refused before YAML parses them.
_MAX_METADATA_BYTES = 16 << 20
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_SQLITE_MAGIC = b"SQLite format 3\x00"


def folder_record(path: Path, producer: str, options: dict[str, Any]) -> dict[str, Any]:
    """A provenance entry for a folder input (a ROS 2 bag).

    ``sha256`` is the hash of a manifest of ``<sha256>  <relative path>`` lines (sorted, as
    ``sha256sum`` prints them); ``files`` lists each file with its size and hash.
    """
    files = []
    for p in bag_folder_files(path):
        files.append({"path": p.relative_to(path).as_posix(), "size_bytes": p.stat().st_size,
                      "sha256": sha256_file(p)})
    manifest = "".join(f"{f['sha256']}  {f['path']}\n" for f in files)
    return {
        "path": str(path),
        "size_bytes": sum(f["size_bytes"] for f in files),
        "sha256": hashlib.sha256(manifest.encode()).hexdigest(),
        "sha256_of": "manifest of the folder's files (sha256sum format)",
        "files": files,
        "producer": producer,
        "producer_version": __version__,
        "options": dict(sorted(options.items())),
    }


def _silent_map() -> TopicMap:
    """A topic map that maps nothing: an MCAP pass that only verifies chunks."""
    base = convention_topic_map()
    return TopicMap(dict.fromkeys(KINDS, ""), base.fields, "verify")


def _check_sqlite_definitions(db: sqlite3.Connection, p: Path, limits: Limits) -> None:
    """Refuse message definitions over the limits in a ROS 2 database (before rosbags parses them).

    Raises:
        IngestError: a definition over ``max_schema_bytes`` or ``max_schema_fields`` (names the setting).
    """
    has = db.execute("SELECT count(*) FROM sqlite_master WHERE type='table' AND name='message_definitions'").fetchone()
    if not has or not has[0]:
        return
    row = db.execute(
        "SELECT topic_type, length(CAST(encoded_message_definition AS BLOB)), "
        "length(encoded_message_definition) - length(replace(encoded_message_definition, char(10), '')) "
        "FROM message_definitions WHERE length(CAST(encoded_message_definition AS BLOB)) > ? "
        "OR length(encoded_message_definition) - length(replace(encoded_message_definition, char(10), '')) > ? "
        "LIMIT 1", (limits.max_schema_bytes, limits.max_schema_fields)).fetchone()
    if row is not None:
        name, size, lines = row
        what = (f"is {size} bytes, over `max_schema_bytes` {limits.max_schema_bytes}"
                if size > limits.max_schema_bytes else
                f"has {lines} lines, over `max_schema_fields` {limits.max_schema_fields}")
        raise IngestError(f"{p}: table message_definitions: message definition {name} {what}")


def _verify_ros2_storage(bag: Path, col: Collector, file: int, files: list[Path], budget: Budget,
                         inflated: dict[Path, Path]) -> None:
    """Integrity checks on a ROS 2 bag's storage files; damage is an IngestError.

    Args:
        bag: the bag folder.
        col, file: the collector and the bag's file record.
        files: the bag's checked regular files.
        budget: the decompression budget and limits.
        inflated: ``.zstd`` storage file -> its decompressed copy (checked in its place).

    Raises:
        IngestError: a storage file fails its check (sqlite3 integrity_check, MCAP CRCs),
            or holds a definition over the limits.
    """
    for original in files:
        p = inflated.get(original, original)
        if p.suffix == ".db3":
            try:
                with closing(sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro&immutable=1", uri=True)) as db:
                    result = [str(r[0]) for r in db.execute("PRAGMA integrity_check(5)").fetchall()]
                    if result == ["ok"]:
                        _check_sqlite_definitions(db, original, budget.limits)
            except (sqlite3.Error, UnicodeDecodeError, ValueError) as err:  # bad bytes in sqlite's messages too
                raise IngestError(f"{original}: damaged bag: sqlite3 cannot read the database ({describe(err, 300)})") from None
            if result != ["ok"]:
                raise IngestError(f"{original}: damaged bag: sqlite3 integrity_check failed: "
                                  f"{' '.join('; '.join(result).split())[:300]}")
            col.integrity(file, f"{original.name}: sqlite3 integrity_check ok (b-tree structure; sqlite3 keeps no "
                                "data checksums)")
        elif p.suffix == ".mcap":
            check = Collector(_silent_map(), strict=True, strict_name=col.strict_name)
            try:
                read_mcap(p, check, budget=budget)
            except IngestError as err:
                raise IngestError(f"damaged bag: {err}; the mcap ingester (`format` mcap {p}) can salvage "
                                  "the intact chunks") from None
            col.integrity(file, f"{p.name}: " + "; ".join(check.files[0].integrity))
        if original in inflated:
            with open_regular(original) as handle:
                head = handle.read(18)
            has_sum = head[:4] == _ZSTD_MAGIC and len(head) > 4 and bool(head[4] & 0x04)
            col.integrity(file, f"{original.name}: zstd file compression, frame checksum "
                                f"{'present' if has_sum else 'absent'}; inflated to {p.stat().st_size} bytes in a "
                                "temporary folder within the decompression budget")


def _read_metadata(bag: Path) -> dict[str, Any]:
    """The bag's metadata.yaml, bounded in size and parsed safely.

    Raises:
        IngestError: too large, not YAML, or not a mapping (one line).
    """
    with open_regular(bag / "metadata.yaml", "a bag's metadata.yaml") as handle:
        raw = handle.read(_MAX_METADATA_BYTES + 1)
    if len(raw) > _MAX_METADATA_BYTES:
        raise IngestError(f"{bag / 'metadata.yaml'}: larger than {_MAX_METADATA_BYTES} bytes; not bag metadata")
    try:
        data = yaml.safe_load(raw)
    except Exception as err:  # yaml raises several types (and tags like !!binary give bytes)
        raise IngestError(f"{bag / 'metadata.yaml'}: not readable YAML ({describe(err, 300)})") from None
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise IngestError(f"{bag / 'metadata.yaml'}: no rosbag2_bagfile_information mapping")
    return data


def _inflate_bag(bag: Path, files: list[Path], tmp: Path, budget: Budget) -> tuple[Path, dict[Path, Path]]:
    """A copy of a file-compressed bag with its ``.zstd`` storage inflated, within the budget.

    Returns:
        ``(folder to read, {original .zstd path: inflated path})``; the bag itself when it
        has no file compression.

    Raises:
        IngestError: a ``.zstd`` file that does not decompress or inflates over the limits.
    """
    data = _read_metadata(bag)
    info = data["rosbag2_bagfile_information"]
    zstd = [p for p in files if p.parent == bag and p.name.endswith(".zstd")]
    if info.get("compression_mode") != "file" and not zstd:
        return bag, {}
    out: dict[Path, Path] = {}
    for p in zstd:
        dest = tmp / p.name[: -len(".zstd")]
        try:
            inflate_zstd_file(p, dest, budget)
        except InflateError as err:
            raise IngestError(f"{p}: {err}") from None
        out[p] = dest

    def strip(name: Any) -> Any:
        return name[: -len(".zstd")] if isinstance(name, str) and name.endswith(".zstd") else name

    info["compression_mode"] = ""
    info["compression_format"] = ""
    if isinstance(info.get("relative_file_paths"), list):
        info["relative_file_paths"] = [strip(n) for n in info["relative_file_paths"]]
    for entry in info.get("files") or []:
        if isinstance(entry, dict):
            entry["path"] = strip(entry.get("path"))
    for p in files:
        if p.parent == bag and p not in out and p.name != "metadata.yaml":
            (tmp / p.name).symlink_to(p.resolve())  # read-only use by rosbags
    (tmp / "metadata.yaml").write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return tmp, out


class _BagReader:
    """Reads one bag (ROS 1 file or ROS 2 folder) into a collector."""

    def __init__(self, path: Path, ros1: bool, col: Collector, msg_dir: Path | None, budget: Budget) -> None:
        self.path, self.ros1, self.col, self.msg_dir, self.budget = path, ros1, col, msg_dir, budget

    def read(self) -> None:
        col, path = self.col, self.path
        fallback = fallback_typestore(self.msg_dir)
        if self.ros1:
            Ros1Reader(path, col, fallback, self.budget).read()
            return
        file = col.open_file(path)
        files = bag_folder_files(path)
        with ExitStack() as stack:
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="forensic-bag-")))
            target, inflated = _inflate_bag(path, files, tmp, self.budget)
            _verify_ros2_storage(path, col, file, files, self.budget, inflated)
            try:
                reader = AnyReader([target], default_typestore=fallback)
                reader.open()
            except Exception as err:  # rosbags, sqlite/apsw, yaml and OS errors
                raise IngestError(f"{path}: cannot open the bag: damaged or not a bag ({describe(err, 300)})") from None
            stack.callback(_close, reader)
            self._messages(reader, file, fallback)

    def _messages(self, reader: AnyReader, file: int, fallback: Any) -> None:
        col, path = self.col, self.path
        wanted = []
        for conn in reader.connections:
            if col.kind_of(conn.topic) is None:
                col.other(file, conn.topic, max(conn.msgcount, 0))
                continue
            where = f"{path}: topic {conn.topic}"
            complete_from(reader.typestore, conn.msgtype, fallback, where)
            wanted.append(conn)
        counts: Counter[int] = Counter()
        n = 0
        try:
            for conn, timestamp, raw in reader.messages(connections=wanted):
                n += 1
                counts[conn.id] += 1
                try:
                    message = reader.deserialize(raw, conn.msgtype)
                except Exception as err:  # rosbags raises several types on bad payloads
                    col.undecodable(file, conn.topic, f"bag time {timestamp} ns", describe(err, 300))
                    continue
                col.add(file, conn.topic, message, timestamp, "")
        except IngestError:
            raise
        except Exception as err:  # storage errors while iterating
            raise IngestError(f"{path}: damaged bag: reading stopped after {n} messages ({describe(err, 300)})") from None
        expected = sum(max(c.msgcount, 0) for c in wanted)
        col.integrity(file, f"bag index/metadata: {expected} messages on mapped topics; {n} read")
        if expected > n:
            col.lost(file, expected - n)
            col.damage(file, "bag index", f"the bag's index lists {expected} messages on mapped topics, {n} were read: "
                                          f"{expected - n} counted lost")
        elif expected != n:
            col.damage(file, "bag index", f"the bag's index lists {expected} messages on mapped topics, {n} were read")


def read_bag(path: Path, ros1: bool, col: Collector, msg_dir: Path | None = None,
             budget: Budget | None = None) -> None:
    """Read one bag into ``col`` (one file record): the reading layer other ingesters reuse.

    ``col`` decides which topics are decoded (:meth:`Collector.kind_of`) and what is kept
    (:meth:`Collector.add`); a subclass may collect other message types than the convention's.

    ``budget`` carries the ingest's limits (:class:`ingest.limits.Budget`; defaults when None).

    Raises:
        IngestError: the bag cannot be opened or is damaged, a limit is hit, or a type is
            known nowhere.
    """
    _BagReader(Path(path), ros1, col, msg_dir, budget or Budget(Limits())).read()


def _close(reader: AnyReader) -> None:
    try:
        reader.close()
    except Exception:  # closing a half-open reader must not mask the real error
        return


def _ingest_bags(name: str, paths: Sequence[Path], options: IngestOptions, ros1: bool) -> Trace:
    col = Collector(load_topic_map(options.topic_map), options.strict, options.name("strict"))
    records = []
    opts = {"format": name, **options.to_json()}
    for path in paths:
        path = Path(path)
        check_input(path)
        if ros1 and path.is_dir():
            raise IngestError(f"{path}: is a folder; ros1bag reads .bag files (a ROS 2 bag folder is `format` ros2bag)")
        if not ros1:
            _check_ros2_folder(path)
        _BagReader(path, ros1, col, options.msg_dir, options.shared_budget).read()
        try:
            records.append(input_record(path, f"ingest.{name}", opts) if ros1
                           else folder_record(path, f"ingest.{name}", opts))
        except OSError as err:
            raise IngestError(f"{path}: cannot hash ({err.strerror or err})") from None
    return build_trace(col, records)


def _check_ros2_folder(path: Path) -> None:
    """Raises IngestError for a path that is not a readable ROS 2 bag folder."""
    if not path.is_dir():
        hint = f"; pass the bag folder {path.parent}" if (path.parent / "metadata.yaml").is_file() else ""
        raise IngestError(f"{path}: a ROS 2 bag is a folder with metadata.yaml; got a file{hint}")
    if not (path / "metadata.yaml").is_file():
        mcaps = sorted(p.name for p in path.glob("*.mcap"))
        hint = (f"; its MCAP storage can be read directly: `format` mcap {path / mcaps[0]}" if mcaps
                else "; `ros2 bag reindex` on a copy can rebuild it")
        raise IngestError(f"{path}: ROS 2 bag folder has no metadata.yaml (an interrupted recording?){hint}")


class Ros2BagIngester(Ingester):
    """ROS 2 bag folders (sqlite3 or MCAP storage) following docs/v2x-log-convention.md."""

    name = "ros2bag"
    description = "ROS 2 bag folder (sqlite3 or mcap storage) of a platoon recorder"

    def sniff(self, path: Path, head: bytes) -> bool:
        if not path.is_dir():  # a storage file of a bag folder: ingest says to pass the folder
            return path.suffix != ".mcap" and (path.parent / "metadata.yaml").is_file() and (
                head.startswith(_SQLITE_MAGIC) or head.startswith(_ZSTD_MAGIC))
        try:
            return (path / "metadata.yaml").is_file() or any(p.suffix in (".db3", ".mcap") for p in path.iterdir())
        except OSError:
            return False

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read ROS 2 bag folders of one recording into a trace.

        Raises:
            IngestError: a damaged bag, an unregistered type (names it), or no usable data.
        """
        return _ingest_bags(self.name, paths, options, ros1=False)


class Ros1BagIngester(Ingester):
    """ROS 1 bags (``#ROSBAG V2.0``) following docs/v2x-log-convention.md."""

    name = "ros1bag"
    description = "ROS 1 bag (.bag) of a platoon recorder"

    def sniff(self, path: Path, head: bytes) -> bool:
        return head.startswith(ROS1_MAGIC)

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read ROS 1 bags of one recording into a trace.

        Raises:
            IngestError: a damaged bag, an unregistered type (names it), or no usable data.
        """
        return _ingest_bags(self.name, paths, options, ros1=True)


register(Ros2BagIngester())
register(Ros1BagIngester())

__all__ = ["MCAP_MAGIC", "ROS1_MAGIC", "Ros1BagIngester", "Ros2BagIngester", "folder_record", "read_bag"]
