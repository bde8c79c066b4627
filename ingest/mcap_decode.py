"""Decoders of MCAP channels: JSON, ROS 2 CDR (``ros2msg`` schemas) and ROS 1 (``ros1msg``).

A channel's decoder turns a message's bytes into a value for :class:`ingest.v2x_common.Collector`;
its schema is checked against the ingest limits before any message is decoded.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.records import Channel, Schema
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from forensic.errors import IngestError
from ingest.limits import Limits
from ingest.ros_types import check_definition, complete_from, normalize_typename, typestore_for_schema
from ingest.v2x_common import MSG_TYPES

Decoder = Callable[[bytes], Any]


def describe(err: BaseException, width: int = 200) -> str:
    """An exception as one line for a warning: its type and at most ``width`` characters of
    its text, whatever the library says."""
    text = " ".join((str(err) or type(err).__name__).split())
    return f"{type(err).__name__}: {text[:width]}"


def make_decoder(path: Path, channel: Channel, schema: Schema | None, kind: str,
                 fallback: Callable[[], Typestore], limits: Limits) -> Decoder:
    """The decoder of a channel of a convention kind.

    Args:
        path: the MCAP file (for messages).
        channel: the channel.
        schema: its schema record, None when the file has none for it.
        kind: the convention kind of its topic (names the default CDR type without a schema).
        fallback: the typestore of the bundled and user definitions (called once a binary
            encoding needs it).
        limits: the ingest limits the schema's definition is checked against.

    Raises:
        IngestError: an unsupported encoding or schema, or a definition that does not parse.
    """
    where = f"{path}: topic {channel.topic} (channel {channel.id})"
    encoding = channel.message_encoding
    if encoding == "json":
        return json.loads
    known = fallback()
    if encoding == "cdr":
        if schema is None:
            name, text = MSG_TYPES[kind], ""
        elif schema.encoding == "ros2msg":
            name, text = schema.name, _text(schema.data, where)
        else:
            raise IngestError(f"{where}: CDR schema encoding {schema.encoding!r} is not supported (ros2msg)")
        store, typename = typestore_for_schema(name, text, known, where, limits)
        return functools.partial(store.deserialize_cdr, typename=typename)
    if encoding == "ros1":
        if schema is None or schema.encoding != "ros1msg":
            raise IngestError(f"{where}: ROS 1 channel without a ros1msg schema")
        typename = normalize_typename(schema.name)
        check_definition(_text(schema.data, where), schema.name, where, limits)
        store = get_typestore(Stores.EMPTY)
        try:
            store.register(get_types_from_msg(_text(schema.data, where), typename))
        except Exception as err:  # rosbags parser errors
            raise IngestError(f"{where}: schema {schema.name!r} does not parse as ros1msg ({err})") from None
        complete_from(store, typename, known, where)
        return functools.partial(store.deserialize_ros1, typename=typename)
    raise IngestError(f"{where}: message encoding {encoding!r} is not supported (json, cdr, ros1)")


def _text(data: bytes, where: str) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise IngestError(f"{where}: schema text is not UTF-8 ({err})") from None
