"""The ``ros2bag`` and ``ros1bag`` ingesters: damage, message types, --msg-dir, sniffing."""

from __future__ import annotations

import contextlib
import random
import shutil
import sqlite3
import tempfile
from contextlib import closing
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from forensic.errors import ForensicError, IngestError
from ingest.record import record_trace, recorded_messages
from ingest.registry import IngestOptions, detect_format, ingest_sources
from ingest.ros_types import SHIPPED_MSG_DIR, read_msg_dir
from ingest.rosbag_log import Ros1BagIngester, Ros2BagIngester
from ingest.v2x_common import DEFAULT_TOPICS, MSG_TYPES
from tests.ingest._v2x import assert_contract_equal, time_limit, tiny_trace, tree

CAR_STATE = """# A vendor's own vehicle state message.
std_msgs/Header header
uint8 car
string name
float64 s
float64 v
float64 a
float64 headway
"""
CAR_MAP = """
[topics]
state = "/acme/car_state"
[fields.state]
stamp = "header.stamp"
vehicle = "car"
vehicle_id = "name"
pos_m = "s"
speed_mps = "v"
accel_mps2 = "a"
gap_m = "headway"
"""


@lru_cache(maxsize=1)
def _good_bags() -> tuple[bytes, dict[str, bytes]]:
    """A tiny ROS 1 bag and a tiny ROS 2 sqlite3 bag folder (file name -> bytes)."""
    with tempfile.TemporaryDirectory() as tmp:
        record_trace(tiny_trace(), Path(tmp) / "t.bag")
        record_trace(tiny_trace(), Path(tmp) / "t.ros2")
        return (Path(tmp) / "t.bag").read_bytes(), tree(Path(tmp) / "t.ros2")


def _ros2_folder(root: Path, files: dict[str, bytes], name: str = "b.ros2") -> Path:
    folder = root / name
    folder.mkdir()
    for rel, data in files.items():
        (folder / rel.replace("t.ros2", name)).write_bytes(data)
    meta = folder / "metadata.yaml"
    if meta.exists():
        meta.write_text(meta.read_text().replace("t.ros2", name))
    return folder


def test_a_ros1_bag_is_found_by_content_whatever_its_name(tmp_path: Path) -> None:
    bag, _ = _good_bags()
    evidence = tmp_path / "evidence.bin"
    evidence.write_bytes(bag)
    before = tree(tmp_path)
    assert detect_format(evidence) == "ros1bag"
    assert_contract_equal(ingest_sources([evidence]), tiny_trace())
    assert tree(tmp_path) == before


def test_truncated_ros1_bags_salvage_the_chunks_before_the_cut(tmp_path: Path) -> None:
    bag, _ = _good_bags()
    path = tmp_path / "cut.bag"
    # The tiny bag: the file header record, one chunk, then its index records, connections and
    # chunk info (records: header length, header, data length, data).
    def record_end(off: int) -> int:
        header = int.from_bytes(bag[off:off + 4], "little")
        return off + 8 + header + int.from_bytes(bag[off + 4 + header:off + 8 + header], "little")

    chunk_end = record_end(record_end(len(b"#ROSBAG V2.0\n")))
    (tmp_path / "whole.bag").write_bytes(bag)
    full = ingest_sources([tmp_path / "whole.bag"]).meta["provenance"][0]["rows"]
    assert bag[chunk_end + 4:chunk_end + 40].find(b"op=\x04") >= 0
    for cut in sorted({0, 5, 13, 100, 4096, 4200, chunk_end - 1, chunk_end, chunk_end + 30, len(bag) - 10,
                       len(bag) - 1}):
        path.write_bytes(bag[:cut])
        try:
            trace = Ros1BagIngester().ingest([path], IngestOptions())
        except IngestError as err:
            assert str(path) in str(err) and "\n" not in str(err)
            assert cut < chunk_end
            continue
        assert cut >= chunk_end  # the cut is in the index section: every message was in the chunk
        prov = trace.meta["provenance"][0]
        assert prov["rows"]["read"] == full["read"]
        assert prov["messages_lost_exact"] is True and all(u["messages"] == 0 for u in prov["unread"])
        with pytest.raises(IngestError, match=r"\(strict\)$"):
            Ros1BagIngester().ingest([path], IngestOptions(strict=True))


def test_flipped_ros1_bags_give_a_trace_or_an_ingest_error(tmp_path: Path) -> None:
    bag, _ = _good_bags()
    path = tmp_path / "flip.bag"
    rng = random.Random(5)
    outcomes = {"trace": 0, "error": 0}
    for _ in range(60):
        data = bytearray(bag)
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(data))
        try:
            Ros1BagIngester().ingest([path], IngestOptions())
            outcomes["trace"] += 1
        except IngestError as err:
            assert str(path) in str(err)
            outcomes["error"] += 1
    assert outcomes["error"] > 0 and outcomes["trace"] > 0  # no checksums: some flips change values silently


def test_ros1_bag_integrity_is_stated_as_absent(tmp_path: Path) -> None:
    bag, _ = _good_bags()
    (tmp_path / "t.bag").write_bytes(bag)
    prov = ingest_sources([tmp_path / "t.bag"]).meta["provenance"][0]
    assert prov["integrity"][0] == "ros1 bag: the format carries no checksums (record lengths and an index only)"


def test_ros2_folder_is_hashed_file_by_file(tmp_path: Path) -> None:
    _, files = _good_bags()
    folder = _ros2_folder(tmp_path, files)
    prov = ingest_sources([folder]).meta["provenance"][0]
    assert [f["path"] for f in prov["files"]] == ["b.ros2.db3", "metadata.yaml"]
    assert prov["size_bytes"] == sum(f["size_bytes"] for f in prov["files"])
    assert any("sqlite3 integrity_check ok" in line for line in prov["integrity"])


@pytest.mark.parametrize("damage", ["truncate", "garbage", "zero-page"])
def test_damaged_sqlite_bags_are_clear_errors(tmp_path: Path, damage: str) -> None:
    _, files = _good_bags()
    folder = _ros2_folder(tmp_path, files)
    db = folder / "b.ros2.db3"
    data = bytearray(db.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 3]
    elif damage == "garbage":
        data = bytearray(b"SQLite format 3\x00" + bytes(range(256)) * 16)
    else:
        data[4096:8192] = bytes(4096)
    db.write_bytes(bytes(data))
    with pytest.raises(IngestError, match=r"damaged"):
        Ros2BagIngester().ingest([folder], IngestOptions())


def test_a_storage_file_inside_a_bag_folder_points_to_the_folder(tmp_path: Path) -> None:
    _, files = _good_bags()
    folder = _ros2_folder(tmp_path, files)
    db = folder / "b.ros2.db3"
    assert detect_format(db) == "ros2bag"
    with pytest.raises(IngestError, match=f"got a file; pass the bag folder {folder}"):
        ingest_sources([db])


def test_ros2_folder_problems_name_the_cause(tmp_path: Path) -> None:
    _, files = _good_bags()
    folder = _ros2_folder(tmp_path, {k: v for k, v in files.items() if k != "metadata.yaml"})
    assert detect_format(folder) == "ros2bag"
    with pytest.raises(IngestError, match="has no metadata.yaml .*ros2 bag reindex"):
        ingest_sources([folder])
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    with pytest.raises(IngestError, match="metadata.yaml: not readable YAML"):
        ingest_sources([folder])
    (folder / "metadata.yaml").write_text(files["metadata.yaml"].decode().replace("t.ros2.db3", "gone.db3"))
    with pytest.raises(IngestError, match="cannot open the bag.*missing"):
        ingest_sources([folder])


def _acme_store() -> Any:
    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, text in read_msg_dir(SHIPPED_MSG_DIR).items():
        store.register(get_types_from_msg(text, name))
    store.register(get_types_from_msg(CAR_STATE, "acme_msgs/msg/CarState"))
    return store


def _write_acme_bag(folder: Path, strip_definitions: bool) -> None:
    """A ROS 2 bag whose state topic has a vendor type; optionally without stored definitions."""
    store = _acme_store()
    time_cls, header_cls = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    car = store.types["acme_msgs/msg/CarState"]
    with Ros2Writer(folder, version=9) as writer:
        conns = {kind: writer.add_connection(DEFAULT_TOPICS[kind], MSG_TYPES[kind], typestore=store)
                 for kind in ("v2v_rx", "v2i_rx", "mode", "meta")}
        conns["state"] = writer.add_connection("/acme/car_state", "acme_msgs/msg/CarState", typestore=store)
        for kind, f in recorded_messages(tiny_trace()):
            sec, nsec = divmod(f["stamp"], 10**9)
            stamp = time_cls(sec=sec, nanosec=nsec)
            if kind == "state":
                msg: Any = car(header=header_cls(stamp=stamp, frame_id="map"), car=f["index"], name=f["vehicle_id"],
                               s=f["pos_m"], v=f["speed_mps"], a=f["accel_mps2"], headway=f["gap_m"])
                typename = "acme_msgs/msg/CarState"
            else:
                values = dict(f, stamp=stamp)
                if kind == "meta":
                    values["mode_index"] = np.array(values["mode_index"], dtype=np.int8)
                    values["mode_gains"] = np.array(values["mode_gains"])
                    values["mode_time_headway_s"] = np.array(values["mode_time_headway_s"])
                typename = MSG_TYPES[kind]
                msg = store.types[typename](**values)
            writer.write(conns[kind], f["stamp"], bytes(store.serialize_cdr(msg, typename)))
    if strip_definitions:
        (db,) = folder.glob("*.db3")
        with closing(sqlite3.connect(db)) as con:
            con.execute("DELETE FROM message_definitions")
            con.commit()


def _msg_dir(root: Path) -> Path:
    folder = root / "msgs"
    (folder / "acme_msgs" / "msg").mkdir(parents=True)
    (folder / "acme_msgs" / "msg" / "CarState.msg").write_text(CAR_STATE)
    return folder


def test_an_unregistered_type_names_the_type_and_msg_dir_fixes_it(tmp_path: Path) -> None:
    bag, tmap = tmp_path / "acme.ros2", tmp_path / "map.toml"
    _write_acme_bag(bag, strip_definitions=True)
    tmap.write_text(CAR_MAP)
    with pytest.raises(IngestError) as err:
        ingest_sources([bag], options=IngestOptions(topic_map=tmap))
    assert "acme_msgs/msg/CarState" in str(err.value) and "pass `msg_dir` with a folder" in str(err.value)
    assert "/acme/car_state" in str(err.value)
    got = ingest_sources([bag], options=IngestOptions(topic_map=tmap, msg_dir=_msg_dir(tmp_path)))
    assert_contract_equal(got, tiny_trace())


def test_stored_definitions_need_no_msg_dir(tmp_path: Path) -> None:
    bag, tmap = tmp_path / "acme.ros2", tmp_path / "map.toml"
    _write_acme_bag(bag, strip_definitions=False)
    tmap.write_text(CAR_MAP)
    assert_contract_equal(ingest_sources([bag], options=IngestOptions(topic_map=tmap)), tiny_trace())


def test_msg_dir_problems_name_the_file(tmp_path: Path) -> None:
    _, files = _good_bags()
    folder = _ros2_folder(tmp_path, files)
    with pytest.raises(IngestError, match="no such folder"):
        ingest_sources([folder], options=IngestOptions(msg_dir=tmp_path / "absent"))
    flat = tmp_path / "flat"
    flat.mkdir()
    (flat / "CarState.msg").write_text(CAR_STATE)
    with pytest.raises(IngestError, match=r"CarState\.msg is not laid out as <package>/msg/<Name>\.msg"):
        ingest_sources([folder], options=IngestOptions(msg_dir=flat))
    bad = tmp_path / "bad"
    (bad / "acme_msgs" / "msg").mkdir(parents=True)
    (bad / "acme_msgs" / "msg" / "Broken.msg").write_text("float64 [[[ x\n")
    with pytest.raises(IngestError, match="acme_msgs/msg/Broken is invalid"):
        ingest_sources([folder], options=IngestOptions(msg_dir=bad))


def _only_forensic_errors(write: Any, ingester: Any) -> None:
    with tempfile.TemporaryDirectory() as tmp, time_limit(30):
        path = write(Path(tmp))
        with contextlib.suppress(ForensicError):
            ingester.ingest([path], IngestOptions())


FUZZ = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=8192), st.sampled_from([b"#ROSBAG V2.0\n", b""]),
       st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 255)), max_size=10), st.booleans())
def test_no_bytes_make_the_ros1_ingester_raise_anything_else(data: bytes, prefix: bytes,
                                                              edits: list[tuple[int, int]], mutate: bool) -> None:
    def write(root: Path) -> Path:
        blob = bytearray(_good_bags()[0] if mutate else prefix + data)
        for pos, value in edits:
            if blob:
                blob[pos % len(blob)] = value
        path = root / "f.bag"
        path.write_bytes(bytes(blob))
        return path

    _only_forensic_errors(write, Ros1BagIngester())


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 255)), min_size=1, max_size=10),
       st.sampled_from(["b.ros2.db3", "metadata.yaml"]), st.integers(0, 10**6))
def test_no_damage_to_a_ros2_bag_raises_anything_else(edits: list[tuple[int, int]], target: str, cut: int) -> None:
    def write(root: Path) -> Path:
        folder = _ros2_folder(root, _good_bags()[1])
        path = folder / target
        blob = bytearray(path.read_bytes())
        for pos, value in edits:
            blob[pos % len(blob)] = value
        path.write_bytes(bytes(blob[: max(len(blob) - cut % 512, 0)]))
        return folder

    _only_forensic_errors(write, Ros2BagIngester())


def test_damaged_bag_folder_copies_are_left_alone(tmp_path: Path) -> None:
    _, files = _good_bags()
    folder = _ros2_folder(tmp_path, files)
    db = folder / "b.ros2.db3"
    db.write_bytes(db.read_bytes()[:5000])
    before = tree(tmp_path)
    with pytest.raises(IngestError):
        ingest_sources([folder])
    assert tree(tmp_path) == before
    shutil.rmtree(folder)
