"""Clock offsets between per-vehicle logs, from messages one log sent and another received.

Each log is on its own clock. A message sent by A at ``s`` (A's clock) and received by B at
``r`` (B's clock) gives ``r - s = latency + theta_B - theta_A`` with ``theta_X`` the offset of
X's clock from the reference clock and ``latency >= 0``. Per ordered pair, the smallest
difference is the one with the least latency. With both directions (NTP's argument)

    theta_B - theta_A = (min(r - s)_AB - min(r - s)_BA) / 2,

exact when the two smallest latencies are equal, and wrong by at most their mean
``(min_AB + min_BA) / 2`` (the half round trip), which is reported as the bound. With one
direction only the estimate is ``min(r - s)_AB`` (latency taken as 0) and the bound is
one-sided: the true offset difference is at most the estimate.

Offsets of every log are chained from the reference log along the path of smallest summed
bound (Dijkstra over the pairs), so each log's offset and bound come from the same pairs.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Any

from ingest.v2x_vehicle import VehicleLog


@dataclass(frozen=True)
class PairOffset:
    """The offset of ``b``'s clock minus ``a``'s, from messages exchanged between them (ns).

    Attributes:
        a, b: log indices. ``offset_ns``: theta_b - theta_a. ``bound_ns``: |error| bound
            (both directions) or None (one direction: the true value is <= the estimate).
        n_ab, n_ba: matched messages a -> b and b -> a.
        min_ab_ns, min_ba_ns: the smallest receive-minus-send differences.
    """

    a: int
    b: int
    offset_ns: int
    bound_ns: int | None
    n_ab: int
    n_ba: int
    min_ab_ns: int | None
    min_ba_ns: int | None

    def to_json(self) -> dict[str, Any]:
        return {"from": self.a, "to": self.b, "offset_ns": self.offset_ns, "bound_ns": self.bound_ns,
                "matched_a_to_b": self.n_ab, "matched_b_to_a": self.n_ba,
                "min_rx_minus_tx_a_to_b_ns": self.min_ab_ns, "min_rx_minus_tx_b_to_a_ns": self.min_ba_ns}


def _min_delay(sender: VehicleLog, receiver: VehicleLog) -> tuple[int, int | None]:
    """(matched count, min receive - send in ns) for messages ``sender`` sent and ``receiver`` got."""
    sent: dict[tuple[Any, ...], int] = {}
    for rec in sender.sent:
        sent.setdefault(rec.key, rec.t_ns)
    n, best = 0, None
    for rec in receiver.received:
        t = sent.get(rec.key)
        if t is None:
            continue
        n += 1
        d = rec.t_ns - t
        best = d if best is None or d < best else best
    return n, best


def pair_offsets(logs: list[VehicleLog]) -> list[PairOffset]:
    """Offsets for every pair of logs that exchanged at least one message."""
    out = []
    for a in range(len(logs)):
        for b in range(a + 1, len(logs)):
            n_ab, d_ab = _min_delay(logs[a], logs[b])
            n_ba, d_ba = _min_delay(logs[b], logs[a])
            if d_ab is not None and d_ba is not None:
                out.append(PairOffset(a, b, (d_ab - d_ba) // 2, max(0, (d_ab + d_ba) // 2), n_ab, n_ba, d_ab, d_ba))
            elif d_ab is not None:
                out.append(PairOffset(a, b, d_ab, None, n_ab, 0, d_ab, None))
            elif d_ba is not None:
                out.append(PairOffset(a, b, -d_ba, None, 0, n_ba, None, d_ba))
    return out


@dataclass(frozen=True)
class ClockSolution:
    """Per log: offset of its clock from the reference's (ns), bound (ns or None), path of logs."""

    offsets_ns: list[int]
    bounds_ns: list[int | None]
    paths: list[list[int] | None]
    pairs: list[PairOffset]
    reference: int


_ONE_WAY_COST = 10**15


def solve(logs: list[VehicleLog], reference: int) -> ClockSolution:
    """Offsets of every log relative to ``reference`` (0 for it; 0 and path None if unreachable)."""
    pairs = pair_offsets(logs)
    edges: dict[int, list[tuple[int, int, int, int | None]]] = {i: [] for i in range(len(logs))}
    for p in pairs:
        cost = p.bound_ns if p.bound_ns is not None else _ONE_WAY_COST
        edges[p.a].append((p.b, cost, p.offset_ns, p.bound_ns))
        edges[p.b].append((p.a, cost, -p.offset_ns, p.bound_ns))
    best: dict[int, tuple[int, int, int | None, list[int]]] = {reference: (0, 0, 0, [reference])}
    heap = [(0, reference)]
    while heap:
        cost, node = heapq.heappop(heap)
        if cost > best[node][0]:
            continue
        _, off, bound, path = best[node]
        for nxt, c, d, b in edges[node]:
            total = cost + c
            if nxt not in best or total < best[nxt][0]:
                nb = None if bound is None or b is None else bound + b
                best[nxt] = (total, off + d, nb, [*path, nxt])
                heapq.heappush(heap, (total, nxt))
    offsets = [best[i][1] if i in best else 0 for i in range(len(logs))]
    bounds = [best[i][2] if i in best else None for i in range(len(logs))]
    paths = [best[i][3] if i in best else None for i in range(len(logs))]
    return ClockSolution(offsets, bounds, paths, pairs, reference)
