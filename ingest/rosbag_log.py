"""Ingesters ``ros2bag`` (sqlite3 or MCAP storage folders) and ``ros1bag`` (``.bag``).

Bags are read with rosbags' ``AnyReader``. Message types come from the definitions stored
in the bag; types the bag does not define are taken from a user's ``--msg-dir``, then from
the shipped ``forensic_msgs`` and the standard ROS 2 types (:mod:`ingest.ros_types`). A type
found nowhere is an :class:`~forensic.errors.IngestError` naming it. Bags are not salvaged:
a damaged bag is an IngestError that says what failed (for an MCAP-storage bag, the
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

from rosbags.highlevel import AnyReader

from forensic import __version__
from forensic.errors import IngestError
from forensic.provenance import input_record, sha256_file
from forensic.trace import Trace
from ingest.mcap_log import MAGIC as MCAP_MAGIC
from ingest.mcap_log import read_mcap
from ingest.registry import Ingester, IngestOptions, register
from ingest.ros_types import complete_from, fallback_typestore
from ingest.v2x_assemble import build_trace
from ingest.v2x_common import KINDS, Collector, TopicMap, convention_topic_map, load_topic_map

ROS1_MAGIC = b"#ROSBAG V2.0"
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_SQLITE_MAGIC = b"SQLite format 3\x00"


def _describe(err: BaseException) -> str:
    text = str(err) or type(err).__name__
    return f"{type(err).__name__}: {text[:300]}"


def folder_record(path: Path, producer: str, options: dict[str, Any]) -> dict[str, Any]:
    """A provenance entry for a folder input (a ROS 2 bag).

    ``sha256`` is the hash of a manifest of ``<sha256>  <relative path>`` lines (sorted, as
    ``sha256sum`` prints them); ``files`` lists each file with its size and hash.
    """
    files = []
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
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


def _verify_ros2_storage(bag: Path, col: Collector, file: int) -> None:
    """Integrity checks on a ROS 2 bag's storage files; damage is an IngestError.

    Raises:
        IngestError: a storage file fails its check (sqlite3 integrity_check, MCAP CRCs).
    """
    for p in sorted(bag.iterdir()):
        if p.suffix == ".db3":
            try:
                with closing(sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro&immutable=1", uri=True)) as db:
                    result = [str(r[0]) for r in db.execute("PRAGMA integrity_check(5)").fetchall()]
            except (sqlite3.Error, UnicodeDecodeError, ValueError) as err:  # bad bytes in sqlite's messages too
                raise IngestError(f"{p}: damaged bag: sqlite3 cannot read the database ({_describe(err)})") from None
            if result != ["ok"]:
                raise IngestError(f"{p}: damaged bag: sqlite3 integrity_check failed: {'; '.join(result)}")
            col.integrity(file, f"{p.name}: sqlite3 integrity_check ok (b-tree structure; sqlite3 keeps no data checksums)")
        elif p.suffix == ".mcap":
            check = Collector(_silent_map(), strict=True)
            try:
                read_mcap(p, check)
            except IngestError as err:
                raise IngestError(f"damaged bag: {err}; the mcap ingester (--format mcap {p}) can salvage "
                                  "the intact chunks") from None
            col.integrity(file, f"{p.name}: " + "; ".join(check.files[0].integrity))
        elif p.name.endswith(".zstd"):
            with open(p, "rb") as handle:
                head = handle.read(18)
            has_sum = head[:4] == _ZSTD_MAGIC and len(head) > 4 and bool(head[4] & 0x04)
            col.integrity(file, f"{p.name}: zstd file compression, frame checksum {'present' if has_sum else 'absent'}; "
                                "decompressed by rosbags into a temporary folder")


class _BagReader:
    """Reads one bag (ROS 1 file or ROS 2 folder) into a collector."""

    def __init__(self, path: Path, ros1: bool, col: Collector, msg_dir: Path | None) -> None:
        self.path, self.ros1, self.col, self.msg_dir = path, ros1, col, msg_dir

    def read(self) -> None:
        col, path = self.col, self.path
        file = col.open_file(path)
        fallback = fallback_typestore(self.msg_dir)
        if self.ros1:
            col.integrity(file, "ros1 bag: the format carries no checksums (record lengths and an index only)")
        else:
            _verify_ros2_storage(path, col, file)
        with ExitStack() as stack:
            target = path
            if self.ros1 and path.suffix != ".bag":
                tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="forensic-bag-"))
                target = Path(tmp) / (path.name + ".bag")
                target.symlink_to(path.resolve())
            try:
                reader = AnyReader([target], default_typestore=fallback)
                reader.open()
            except Exception as err:  # rosbags, sqlite/apsw, yaml and OS errors
                raise IngestError(f"{path}: cannot open the bag: damaged or not a bag ({_describe(err)})") from None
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
                    col.undecodable(file, conn.topic, f"bag time {timestamp} ns", _describe(err))
                    continue
                col.add(file, conn.topic, message, timestamp, "")
        except IngestError:
            raise
        except Exception as err:  # storage errors while iterating
            raise IngestError(f"{path}: damaged bag: reading stopped after {n} messages ({_describe(err)})") from None
        expected = sum(max(c.msgcount, 0) for c in wanted)
        col.integrity(file, f"bag index/metadata: {expected} messages on mapped topics; {n} read")
        if expected != n:
            col.damage(file, "bag index", f"the bag's index lists {expected} messages on mapped topics, {n} were read")


def read_bag(path: Path, ros1: bool, col: Collector, msg_dir: Path | None = None) -> None:
    """Read one bag into ``col`` (one file record): the reading layer other ingesters reuse.

    ``col`` decides which topics are decoded (:meth:`Collector.kind_of`) and what is kept
    (:meth:`Collector.add`); a subclass may collect other message types than the convention's.

    Raises:
        IngestError: the bag cannot be opened or is damaged, or a type is known nowhere.
    """
    _BagReader(Path(path), ros1, col, msg_dir).read()


def _close(reader: AnyReader) -> None:
    try:
        reader.close()
    except Exception:  # closing a half-open reader must not mask the real error
        return


def _ingest_bags(name: str, paths: Sequence[Path], options: IngestOptions, ros1: bool) -> Trace:
    col = Collector(load_topic_map(options.topic_map), options.strict)
    records = []
    opts = {"format": name, **options.to_json()}
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise IngestError(f"{path}: no such file or folder")
        if ros1 and path.is_dir():
            raise IngestError(f"{path}: is a folder; ros1bag reads .bag files (a ROS 2 bag folder is --format ros2bag)")
        if not ros1:
            _check_ros2_folder(path)
        _BagReader(path, ros1, col, options.msg_dir).read()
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
        hint = (f"; its MCAP storage can be read directly: --format mcap {path / mcaps[0]}" if mcaps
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
