"""Platoon chains in NGSIM: who follows whom, in which lane, and when.

NGSIM gives, for every vehicle and frame, its ``Preceding`` vehicle (0 = none) and its
``Lane_ID``. A *chain* is a leader and followers ``v_0 <- v_1 <- ... <- v_{n-1}`` where each
``v_i`` has ``Preceding = v_{i-1}`` in one lane, all at once over some time window.

The whole file is first reduced (streaming, see :func:`ingest.ngsim.scan_follow_graph`) to a
small :class:`FollowGraph`: per vehicle its time spans, per (lane, predecessor, follower) the
time spans of the relation. Chains are then searched on that graph; their windows are
estimates (a relation span may have holes), the exact frames are computed from the rows of
the chosen vehicles only.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import polars as pl

#: A vehicle id seen again after this gap (ms) is another trajectory (NGSIM periods reuse ids).
TRAJECTORY_GAP_MS = 60_000
#: A chain must be present at once for at least this long to count (s).
MIN_PLATOON_S = 5.0
#: Nodes the chain search may expand per leader (bounds the search on dense traffic).
SEARCH_BUDGET = 20_000


def format_ref(location: str, vehicle: int, t_first_ms: int | None = None) -> str:
    """A qualified vehicle reference ``[LOCATION:]ID[@T_FIRST_MS]`` as ``--vehicle`` takes it."""
    text = f"{location}:{vehicle}" if location else str(vehicle)
    return f"{text}@{t_first_ms}" if t_first_ms is not None else text


@dataclass(frozen=True)
class Span:
    """A vehicle trajectory (or a follow relation) over time.

    Attributes:
        location: NGSIM ``Location`` (empty for the legacy text files).
        vehicle: ``Vehicle_ID`` (the follower, for a relation).
        t_first_ms, t_last_ms: first and last ``Global_Time`` seen, ms since 1970.
        rows: rows in the span.
        lane: ``Lane_ID`` of a relation (``None`` for a vehicle span).
        preceding: the predecessor of a relation (``None`` for a vehicle span).
    """

    location: str
    vehicle: int
    t_first_ms: int
    t_last_ms: int
    rows: int
    lane: int | None = None
    preceding: int | None = None


@dataclass(frozen=True)
class Chain:
    """A platoon chain found in the follow graph.

    Attributes:
        location: NGSIM ``Location`` (empty for the legacy text files).
        lane: the ``Lane_ID`` the chain drives in.
        vehicle_ids: ``Vehicle_ID`` s, leader first, then followers in order.
        t_first_ms, t_last_ms: the estimated window where all are present, ms since 1970.
        leader_t_first_ms: first ``Global_Time`` of the leader's trajectory (qualifies its id).
    """

    location: str
    lane: int
    vehicle_ids: tuple[int, ...]
    t_first_ms: int
    t_last_ms: int
    leader_t_first_ms: int

    @property
    def length(self) -> int:
        return len(self.vehicle_ids)

    @property
    def duration_s(self) -> float:
        return (self.t_last_ms - self.t_first_ms) / 1000.0

    @property
    def leader_ref(self) -> str:
        """The qualified leader reference to select this platoon with."""
        return format_ref(self.location, self.vehicle_ids[0], self.leader_t_first_ms)

    def describe(self, platoon: str = "platoon") -> str:
        """One line for humans, the leader reference after ``platoon`` (how the caller names
        the platoon selection)."""
        where = f"{self.location} " if self.location else ""
        return (f"{platoon} {self.leader_ref}: {self.length} vehicles {list(self.vehicle_ids)} "
                f"in {where}lane {self.lane}, about {self.duration_s:.1f} s")

    def to_json(self) -> dict[str, object]:
        return {
            "leader": self.leader_ref,
            "location": self.location,
            "lane": self.lane,
            "vehicle_ids": list(self.vehicle_ids),
            "length": self.length,
            "t_first_ms": self.t_first_ms,
            "t_last_ms": self.t_last_ms,
            "duration_s": self.duration_s,
        }


def merge_spans(buckets: pl.DataFrame, keys: list[str]) -> pl.DataFrame:
    """Merge per-minute aggregates into spans separated by more than the trajectory gap.

    Args:
        buckets: columns ``keys`` plus ``t_min``, ``t_max`` (ms) and ``n`` (rows).
        keys: the grouping columns.

    Returns:
        One row per (keys, span): ``keys``, ``t_min``, ``t_max``, ``n``.
    """
    if buckets.height == 0:
        return buckets.select(*keys, "t_min", "t_max", "n")
    ordered = buckets.sort([*keys, "t_min"])
    ordered = ordered.with_columns(
        ((pl.col("t_min") - pl.col("t_max").cum_max().shift(1)) > TRAJECTORY_GAP_MS)
        .fill_null(False).cast(pl.Int32).cum_sum().over(keys).alias("__span")
    )
    return (
        ordered.group_by([*keys, "__span"], maintain_order=True)
        .agg(pl.col("t_min").min(), pl.col("t_max").max(), pl.col("n").sum())
        .drop("__span")
    )


@dataclass
class FollowGraph:
    """Vehicle spans and follow relations of one NGSIM file.

    Attributes:
        vehicles: ``(location, vehicle)`` -> its trajectory spans, by time.
        relations: ``(location, preceding)`` -> relation spans whose ``preceding`` it is.
        file_rows: data rows in the file (blank lines excluded).
    """

    vehicles: dict[tuple[str, int], list[Span]]
    relations: dict[tuple[str, int], list[Span]]
    file_rows: int

    @classmethod
    def from_buckets(cls, buckets: pl.DataFrame, file_rows: int) -> FollowGraph:
        """Build the graph from per-minute aggregates.

        Args:
            buckets: columns ``loc`` (str), ``vid``, ``lane``, ``pred`` (int, null where the
                cell did not parse), ``t_min``, ``t_max`` (ms), ``n``.
            file_rows: data rows in the file.
        """
        good = buckets.drop_nulls(["loc", "vid", "t_min", "t_max"])
        vehicles: dict[tuple[str, int], list[Span]] = defaultdict(list)
        per_vehicle = good.group_by(["loc", "vid", "t_min", "t_max"]).agg(pl.col("n").sum())
        for loc, vid, t0, t1, n in merge_spans(per_vehicle, ["loc", "vid"]).sort(
                ["loc", "vid", "t_min"]).iter_rows():
            vehicles[(loc, vid)].append(Span(loc, vid, t0, t1, n))
        relations: dict[tuple[str, int], list[Span]] = defaultdict(list)
        rel = good.drop_nulls(["lane", "pred"]).filter(pl.col("pred") > 0)
        rel = merge_spans(rel.select("loc", "lane", "pred", "vid", "t_min", "t_max", "n"),
                          ["loc", "lane", "pred", "vid"])
        for loc, lane, pred, vid, t0, t1, n in rel.sort(["loc", "pred", "t_min", "vid"]).iter_rows():
            relations[(loc, pred)].append(Span(loc, vid, t0, t1, n, lane=lane, preceding=pred))
        return cls(dict(vehicles), dict(relations), file_rows)

    def leader_spans(self, vehicle: int, location: str | None, t_ms: int | None) -> list[Span]:
        """Trajectories of ``vehicle`` matching an optional location and a time inside them."""
        out = []
        for (loc, vid), spans in sorted(self.vehicles.items()):
            if vid != vehicle or (location is not None and loc != location):
                continue
            out.extend(s for s in spans if t_ms is None or s.t_first_ms <= t_ms <= s.t_last_ms)
        return out

    def best_chain(self, leader: Span, length: int | None = None,
                   min_duration_s: float = MIN_PLATOON_S) -> Chain | None:
        """The longest chain led by ``leader`` (or the longest-lasting one of ``length``).

        Chains compare by (vehicles, duration); with ``length`` the search stops at that many
        vehicles. Returns ``None`` when the leader has no follower for ``min_duration_s``.
        """
        min_ms = int(min_duration_s * 1000)
        budget = [SEARCH_BUDGET]
        best = self._extend(leader.location, (leader.vehicle,), None,
                            leader.t_first_ms, leader.t_last_ms, length, min_ms, budget)
        members, lane, lo, hi = best
        if len(members) < 2 or lane is None:
            return None
        return Chain(leader.location, lane, members, lo, hi, leader.t_first_ms)

    def _extend(self, loc: str, members: tuple[int, ...], lane: int | None, lo: int, hi: int,
                length: int | None, min_ms: int,
                budget: list[int]) -> tuple[tuple[int, ...], int | None, int, int]:
        """Depth-first search for the best continuation of a chain (members, lane, window)."""
        best = (members, lane, lo, hi)
        if length is not None and len(members) >= length:
            return best
        candidates = []
        for rel in self.relations.get((loc, members[-1]), ()):
            if (lane is not None and rel.lane != lane) or rel.vehicle in members:
                continue
            a, b = max(lo, rel.t_first_ms), min(hi, rel.t_last_ms)
            if b - a >= min_ms:
                candidates.append((b - a, rel, a, b))
        candidates.sort(key=lambda c: (-c[0], c[1].vehicle, c[1].t_first_ms))
        for _, rel, a, b in candidates:
            if budget[0] <= 0:
                break
            budget[0] -= 1
            found = self._extend(loc, (*members, rel.vehicle), rel.lane, a, b, length, min_ms, budget)
            if _score(found) > _score(best):
                best = found
        return best

    def longest_chains(self, top: int = 10, min_duration_s: float = MIN_PLATOON_S) -> list[Chain]:
        """The ``top`` longest chains of the file, leaders distinct, sub-chains left out.

        Sorted by vehicles (descending), duration (descending), then location and leader.
        """
        found = []
        for key in sorted(self.relations):
            for span in self.vehicles.get(key, ()):
                chain = self.best_chain(span, None, min_duration_s)
                if chain is not None:
                    found.append(chain)
        found.sort(key=lambda c: (-c.length, -c.duration_s, c.location, c.vehicle_ids))
        listed: list[Chain] = []
        for chain in found:
            if any(_is_sub_chain(chain, other) for other in listed):
                continue
            listed.append(chain)
            if len(listed) >= top:
                break
        return listed


def _score(found: tuple[tuple[int, ...], int | None, int, int]) -> tuple[int, int]:
    members, _, lo, hi = found
    return (len(members), hi - lo if len(members) > 1 else 0)


def _is_sub_chain(chain: Chain, other: Chain) -> bool:
    """Whether ``chain``'s vehicles are a contiguous run of ``other``'s, same place and lane."""
    if chain.location != other.location or chain.lane != other.lane or chain.length > other.length:
        return False
    ids, big = chain.vehicle_ids, other.vehicle_ids
    return any(big[i:i + len(ids)] == ids for i in range(len(big) - len(ids) + 1))
