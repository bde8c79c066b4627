"""The registry of ingesters and ``--format auto`` sniffing.

Each ingester module defines one :class:`Ingester` subclass and registers an instance with
:func:`register` at import time. :data:`INGESTER_MODULES` lists every module of the family;
a test checks that each of them registers (a forgotten import silently drops a parser).
"""

from __future__ import annotations

import importlib
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forensic.errors import IngestError
from forensic.trace import Trace
from ingest.files import check_input, open_regular
from ingest.limits import Budget, Limits

#: Every module of the ingester family, imported by :func:`load_all`.
INGESTER_MODULES: tuple[str, ...] = (
    "ingest.ngsim",
    "ingest.epa",
    "ingest.mcap_log",
    "ingest.rosbag_log",
    "ingest.ngsim_mat",
    "ingest.openacc",
    "ingest.carma",
    "ingest.etsi_cam",
    "ingest.j2735_json",
)

#: Bytes read from the start of a file for sniffing.
SNIFF_BYTES = 64 * 1024


@dataclass(frozen=True)
class IngestOptions:
    """Options of ``forensic ingest`` that ingesters may use.

    Attributes:
        vehicle: NGSIM: one vehicle id as a leader profile.
        platoon: NGSIM: the leader id of a platoon chain.
        length: NGSIM: the platoon length (vehicles including the leader).
        topic_map: a TOML file mapping a user's topics and fields to the convention.
        msg_dir: a folder of ROS ``.msg`` definitions.
        strict: damaged input is an error instead of salvage with warnings.
        extra: ingester-specific options.
        limits: resource bounds (:class:`ingest.limits.Limits`).
        budget: the decompression budget shared by every input of one ingest (made from
            ``limits`` when not given).
        names: how messages name the settings (``vehicle``, ``platoon``, ``length``,
            ``strict``): the settings themselves unless the caller spells them otherwise (the
            CLI passes its flags); not part of the options' record.
    """

    vehicle: str | None = None
    platoon: str | None = None
    length: int | None = None
    topic_map: Path | None = None
    msg_dir: Path | None = None
    strict: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    limits: Limits = field(default_factory=Limits)
    budget: Budget | None = field(default=None, compare=False, repr=False)
    names: dict[str, str] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        self.limits.validate()
        if self.budget is None:
            object.__setattr__(self, "budget", Budget(self.limits))

    @property
    def shared_budget(self) -> Budget:
        """The decompression budget of this ingest."""
        assert self.budget is not None  # set in __post_init__
        return self.budget

    def name(self, setting: str) -> str:
        """How messages name a setting (``vehicle``, ``platoon``, ``length``, ``strict``)."""
        return self.names.get(setting, setting)

    def refuse_selection(self, what: str) -> None:
        """For a format that holds one drive or one platoon: a vehicle or platoon selection
        is an error.

        Args:
            what: ``"<format>: <what the file is>"``, the start of the message.

        Raises:
            IngestError: a selection was given.
        """
        if self.vehicle or self.platoon or self.length:
            names = "/".join(self.name(s) for s in ("vehicle", "platoon", "length"))
            raise IngestError(f"{what}; {names} do not apply")

    def to_json(self) -> dict[str, Any]:
        return {
            "vehicle": self.vehicle,
            "platoon": self.platoon,
            "length": self.length,
            "topic_map": str(self.topic_map) if self.topic_map else None,
            "msg_dir": str(self.msg_dir) if self.msg_dir else None,
            "strict": self.strict,
            "limits": self.limits.to_json(),
            **self.extra,
        }


class Ingester:
    """Base class of ingesters.

    Subclasses set :attr:`name` (the ``--format`` value) and :attr:`description`, and
    implement :meth:`sniff` and :meth:`ingest`.
    """

    name: str = ""
    description: str = ""
    #: Formats this one is a specialisation of (a CARMA bag is also a ROS bag): when both
    #: sniff a file, the specialised one is chosen.
    refines: tuple[str, ...] = ()
    #: Reads one log per vehicle and merges a folder of them into one platoon trace.
    per_vehicle: bool = False

    def sniff(self, path: Path, head: bytes) -> bool:
        """Cheap, content-based check whether ``path`` is in this format.

        Args:
            path: the input (a file or, for ROS 2 bags, a folder).
            head: up to :data:`SNIFF_BYTES` first bytes of the file (empty for folders).
        """
        raise NotImplementedError

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read the inputs into one trace.

        Raises:
            IngestError: naming the file and the place.
        """
        raise NotImplementedError


REGISTRY: dict[str, Ingester] = {}


def register(ingester: Ingester) -> Ingester:
    """Add an ingester to the registry.

    Raises:
        ValueError: the name is empty or already registered.
    """
    if not ingester.name:
        raise ValueError(f"{type(ingester).__name__}: ingester has no name")
    if ingester.name in REGISTRY:
        raise ValueError(f"ingester {ingester.name!r} is already registered")
    REGISTRY[ingester.name] = ingester
    return ingester


def load_all() -> dict[str, Ingester]:
    """Import every ingester module and return the registry."""
    for module in INGESTER_MODULES:
        importlib.import_module(module)
    return REGISTRY


def read_head(path: Path) -> bytes:
    """The first :data:`SNIFF_BYTES` of a file (empty for a folder).

    Raises:
        IngestError: the path does not exist or cannot be read.
    """
    if stat.S_ISDIR(check_input(path).st_mode):
        return b""
    try:
        with open_regular(path) as handle:
            return handle.read(SNIFF_BYTES)
    except OSError as err:
        raise IngestError(f"{path}: cannot read ({err.strerror or err})") from None


def detect_format(path: Path) -> str:
    """The name of the one ingester whose sniffer accepts ``path``.

    Raises:
        IngestError: no ingester, or more than one, accepts it (lists the formats tried).
    """
    registry = load_all()
    head = read_head(path)
    hits = [name for name, ing in registry.items() if ing.sniff(path, head)]
    refined = {base for name in hits for base in registry[name].refines}
    hits = [name for name in hits if name not in refined]
    if len(hits) == 1:
        return hits[0]
    tried = ", ".join(sorted(registry))
    if not hits:
        raise IngestError(f"{path}: unknown input format (tried: {tried}); pass `format`")
    raise IngestError(f"{path}: ambiguous input format, matches {', '.join(hits)}; pass `format`")


def per_vehicle_format(folder: Path) -> str | None:
    """The per-vehicle format whose logs a folder (not itself a ROS 2 bag) holds, or None."""
    if not folder.is_dir() or (folder / "metadata.yaml").is_file():
        return None
    hits = [name for name, ing in load_all().items() if ing.per_vehicle and ing.sniff(folder, b"")]
    return hits[0] if len(hits) == 1 else None


def ingest_sources(paths: Sequence[Path], fmt: str = "auto",
                   options: IngestOptions | None = None) -> Trace:
    """Ingest one or more inputs of one format into a trace.

    Raises:
        IngestError: unknown format, mixed formats, or an ingester's own error.
    """
    registry = load_all()
    options = options or IngestOptions()
    if not paths:
        raise IngestError("no input given")
    if fmt == "auto":
        formats = {detect_format(Path(p)) for p in paths}
        if len(formats) > 1:
            raise IngestError(f"inputs are of several formats ({', '.join(sorted(formats))}); ingest them separately")
        fmt = formats.pop()
    if fmt not in registry:
        raise IngestError(f"unknown `format` {fmt!r}; known: auto, {', '.join(sorted(registry))}")
    for p in paths:  # a FIFO or a device is refused here, under every --format, before any open
        check_input(Path(p))
    return registry[fmt].ingest([Path(p) for p in paths], options)
