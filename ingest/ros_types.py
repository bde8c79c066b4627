"""ROS message types for the log ingesters: shipped ``.msg`` files, ``--msg-dir``, schemas.

A type is looked up, in order, in the definitions stored in the log itself, in a user's
``--msg-dir`` (a folder of ``<package>/msg/<Name>.msg`` files), in the definitions shipped in
``ingest/msg`` (``forensic_msgs``), and in the standard ROS 2 types of rosbags' Humble store.
A type found nowhere is an :class:`~forensic.errors.IngestError` that names it and suggests
``--msg-dir``; rosbags' bare ``KeyError`` never escapes.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any, cast

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from forensic.errors import IngestError
from ingest.files import open_regular
from ingest.limits import Limits

#: The ``.msg`` definitions shipped with the package (``forensic_msgs``).
SHIPPED_MSG_DIR = Path(__file__).with_name("msg")
#: Largest .msg file read from --msg-dir.
_MAX_MSG_FILE_BYTES = 1 << 20

#: Message types of the V2X log convention (docs/v2x-log-convention.md).
VEHICLE_STATE = "forensic_msgs/msg/VehicleState"
V2V_MESSAGE = "forensic_msgs/msg/V2VMessage"
MODE_COMMAND = "forensic_msgs/msg/ModeCommand"
PLATOON_META = "forensic_msgs/msg/PlatoonMeta"


def normalize_typename(name: str) -> str:
    """``pkg/Name`` -> ``pkg/msg/Name`` (ROS 1 and MCAP spellings); other names unchanged."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


def read_msg_dir(folder: Path) -> dict[str, str]:
    """The ``.msg`` files of a folder laid out as ``<package>/msg/<Name>.msg``.

    Returns:
        Type name (``pkg/msg/Name``) -> definition text.

    Raises:
        IngestError: the folder does not exist, a file is outside the layout or unreadable.
    """
    if not folder.is_dir():
        raise IngestError(f"`msg_dir` {folder}: no such folder")
    found: dict[str, str] = {}
    for path in sorted(folder.rglob("*.msg")):
        if path.parent.name != "msg" or path.parent.parent == path.parent:
            raise IngestError(
                f"`msg_dir` {folder}: {path} is not laid out as <package>/msg/<Name>.msg"
            )
        try:
            with open_regular(path, "a .msg definition") as handle:
                raw = handle.read(_MAX_MSG_FILE_BYTES + 1)
            if len(raw) > _MAX_MSG_FILE_BYTES:
                raise IngestError(f"`msg_dir` {folder}: {path} is larger than {_MAX_MSG_FILE_BYTES} bytes")
            text = raw.decode("utf-8")
        except IngestError:
            raise
        except (OSError, UnicodeDecodeError) as err:
            raise IngestError(f"`msg_dir` {folder}: cannot read {path} ({err})") from None
        found[f"{path.parent.parent.name}/msg/{path.stem}"] = text
    return found


def check_definition(text: str, typename: str, where: str, limits: Limits) -> None:
    """Refuse a message definition larger than the limits before any parser sees it.

    Fields are the lines that are not blank, comments, ``===`` separators or ``MSG:``
    headers, over all the types the text defines.

    Raises:
        IngestError: over ``max_schema_bytes`` or ``max_schema_fields`` (names the setting).
    """
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > limits.max_schema_bytes:
        raise IngestError(f"{where}: message definition {typename} is {size} bytes, over "
                          f"`max_schema_bytes` {limits.max_schema_bytes}")
    if text.count("\n") < limits.max_schema_fields:
        return
    n = 0
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith(("#", "===", "MSG:")):
            n += 1
    if n > limits.max_schema_fields:
        raise IngestError(f"{where}: message definition {typename} has {n} field lines, over "
                          f"`max_schema_fields` {limits.max_schema_fields}")


def _register_texts(store: Typestore, texts: dict[str, str], where: str) -> None:
    """Parse and register message definitions, naming the offending type on failure.

    Raises:
        IngestError: a definition does not parse or conflicts with one already known.
    """
    for name, text in texts.items():
        try:
            store.register(get_types_from_msg(text, name))
        except Exception as err:  # rosbags raises TypesysError and parser errors
            raise IngestError(f"{where}: message definition {name} is invalid ({err})") from None


@lru_cache(maxsize=8)
def _fallback_cached(msg_dir: str | None, _signature: tuple[tuple[str, int, int], ...]) -> Typestore:
    store = get_typestore(Stores.ROS2_HUMBLE)
    _register_texts(store, read_msg_dir(SHIPPED_MSG_DIR), f"shipped definitions {SHIPPED_MSG_DIR}")
    if msg_dir is not None:
        _register_texts(store, read_msg_dir(Path(msg_dir)), f"`msg_dir` {msg_dir}")
    return store


def fallback_typestore(msg_dir: Path | None) -> Typestore:
    """Standard ROS 2 types + shipped ``forensic_msgs`` + the user's ``--msg-dir``.

    Raises:
        IngestError: a ``--msg-dir`` problem (names the file and type).
    """
    if msg_dir is None:
        return _fallback_cached(None, ())
    # The cache key includes each file's size and mtime: an edited --msg-dir is re-read.
    signature = tuple(sorted((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in msg_dir.rglob("*.msg")))
    return _fallback_cached(str(msg_dir.resolve()), signature)


def dependencies(store: Typestore, typename: str) -> list[str]:
    """``typename`` and every type it uses, depth first; names missing from ``store`` included."""
    seen: list[str] = []
    stack = [typename]
    while stack:
        name = stack.pop()
        if name in seen:
            continue
        seen.append(name)
        if name not in store.fielddefs:
            continue
        for _, desc in store.fielddefs[name][1]:
            node, arg = desc
            if node == Nodetype.NAME:
                stack.append(str(arg))
            elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                sub, _count = cast(tuple[Any, int], arg)
                if sub[0] == Nodetype.NAME:
                    stack.append(str(sub[1]))
    return seen


def missing_types(store: Typestore, typename: str) -> list[str]:
    """Types needed for ``typename`` that ``store`` does not know."""
    return [t for t in dependencies(store, typename) if t not in store.fielddefs]


def complete_from(store: Typestore, typename: str, fallback: Typestore, where: str) -> None:
    """Register into ``store`` what ``typename`` needs and ``fallback`` knows.

    Raises:
        IngestError: a type is known nowhere (names it and suggests ``--msg-dir``), or a
            fallback definition conflicts with the log's.
    """
    for _ in range(32):  # each round adds at least one type or stops
        missing = missing_types(store, typename)
        if not missing:
            return
        unknown = [t for t in missing if t not in fallback.fielddefs]
        if unknown:
            used = "" if unknown[0] == typename else f" (used by {typename})"
            raise IngestError(
                f"{where}: message type {unknown[0]}{used} has no definition in the log and is "
                "not registered; pass `msg_dir` with a folder of <package>/msg/<Name>.msg files"
            )
        try:
            store.register({t: fallback.fielddefs[t] for t in missing})
        except Exception as err:  # TypesysError on conflicting definitions
            raise IngestError(f"{where}: cannot register {missing} ({err})") from None
    raise IngestError(f"{where}: message type {typename}: dependency chain too deep")


def typestore_for_schema(typename: str, text: str, fallback: Typestore, where: str,
                         limits: Limits | None = None) -> tuple[Typestore, str]:
    """A typestore that can decode ``typename`` from a ``ros2msg`` schema text.

    Args:
        typename: the schema name (``pkg/msg/Name`` or ``pkg/Name``).
        text: the schema text with its dependencies (``MSG:`` sections); may be empty.
        fallback: where to look for types the text does not define.
        where: file and place for error messages.
        limits: size limits of the definition (defaults when None).

    Returns:
        ``(store, normalized typename)``.

    Raises:
        IngestError: the text is over the limits, does not parse, or a type is known nowhere.
    """
    check_definition(text, typename, where, limits or Limits())
    name = normalize_typename(typename)
    store = get_typestore(Stores.EMPTY)
    if text.strip():
        try:
            store.register(get_types_from_msg(text, name))
        except Exception as err:  # rosbags parser errors are of several types
            raise IngestError(f"{where}: schema {typename!r} does not parse as ros2msg ({err})") from None
    complete_from(store, name, fallback, where)
    return store, name
