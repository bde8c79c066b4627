"""Attack policies of the paper on the V2V and V2I channels.

V2V attacks change the predecessor control ``u_{i-1}`` that follower ``i`` receives
(additive anomaly); V2I attacks change the mode ``alpha`` that follower ``i`` runs
(multiplicative anomaly, a compromised switching attack).

Kinds (``channel``/``kind``):

- ``v2v/dos``: no V2V message reaches the vehicle from ``start_s``; the vehicle holds the
  last value received (paper's DoS: ``u_{i-1}(t0)``). DDoS is the same on several vehicles.
- ``v2v/dos-cut``: the variant that cuts the link (``theta_i = 0``): no message and the
  vehicle drops the feed-forward term.
- ``v2v/fdi``: a wrong ``u_{i-1}``: the constant ``value`` (m/s^2).
- ``v2v/fdi-offset``: the true ``u_{i-1}`` plus ``value`` (m/s^2).
- ``v2v/replay``: ``u_{i-1}`` recorded over ``[start - window, start]`` is replayed in a
  loop from ``start_s`` (messages keep their original sequence numbers).
- ``v2i/fdi``: the vehicle receives and runs the wrong ``mode``.
- ``v2i/dos``: no mode command reaches the vehicle; it keeps the mode it had at ``start_s``.
- ``v2i/replay``: the mode commands of ``[start - window, start]`` are replayed in a loop.

Every attack may end (``end_s``); after it the channel is intact again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from forensic.config_values import field as _field
from forensic.config_values import number_field
from forensic.errors import ConfigError

#: Tolerance in s on attack start and end times (sample times k * dt carry rounding).
TIME_TOL_S = 1e-9

V2V_KINDS = ("dos", "dos-cut", "fdi", "fdi-offset", "replay")
V2I_KINDS = ("dos", "fdi", "replay")


@dataclass(frozen=True)
class Attack:
    """One attack on one channel of a set of followers.

    Attributes:
        channel: ``v2v`` or ``v2i``.
        kind: see the module docstring.
        vehicles: attacked followers (platoon indices >= 1).
        start_s: activation time in s from the trace start.
        end_s: end time in s, or None for "until the end".
        value: m/s^2, for ``v2v/fdi`` (injected value) and ``v2v/fdi-offset`` (offset).
        mode: mode index for ``v2i/fdi``.
        window_s: recorded window length in s for ``replay``.
    """

    channel: str
    kind: str
    vehicles: tuple[int, ...]
    start_s: float
    end_s: float | None = None
    value: float | None = None
    mode: int | None = None
    window_s: float | None = None

    def active(self, t_s: float) -> bool:
        """Whether the attack acts at time ``t_s`` (s from trace start).

        Over ``[start_s, end_s)``, with a tolerance of :data:`TIME_TOL_S` on both ends so
        that a sample time ``k * dt`` that misses ``start_s`` by rounding still counts
        (the simulator's truth columns use the same rule).
        """
        end = float("inf") if self.end_s is None else self.end_s
        return self.start_s - TIME_TOL_S <= t_s < end - TIME_TOL_S

    def to_json(self) -> dict[str, Any]:
        return {
            "channel": self.channel,
            "kind": self.kind,
            "vehicles": list(self.vehicles),
            "start_s": self.start_s,
            "end_s": self.end_s,
            "value": self.value,
            "mode": self.mode,
            "window_s": self.window_s,
        }


def parse_attack(data: Any, where: str, n_vehicles: int, mode_lookup: Any) -> Attack:
    """Validate one attack table (from TOML or JSON).

    Args:
        data: a mapping with the fields of :class:`Attack`.
        where: the field path for error messages (``attacks[0]``).
        n_vehicles: platoon size including the leader.
        mode_lookup: callable mapping a mode name or index to a mode index.

    Raises:
        ConfigError: naming the field that is wrong.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    known = {"channel", "kind", "vehicles", "start_s", "end_s", "value", "mode", "window_s"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{_field(where, unknown[0])}: unknown field (known: {sorted(known)})")
    channel = data.get("channel")
    if channel not in ("v2v", "v2i"):
        raise ConfigError(f"{_field(where, 'channel')}: expected 'v2v' or 'v2i', got {channel!r}")
    kinds = V2V_KINDS if channel == "v2v" else V2I_KINDS
    kind = data.get("kind")
    if kind not in kinds:
        raise ConfigError(f"{_field(where, 'kind')}: expected one of {list(kinds)}, got {kind!r}")
    vehicles = data.get("vehicles")
    if isinstance(vehicles, int) and not isinstance(vehicles, bool):
        vehicles = [vehicles]
    if not isinstance(vehicles, list) or not vehicles:
        raise ConfigError(f"{_field(where, 'vehicles')}: expected a non-empty list of follower indices")
    for v in vehicles:
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v < n_vehicles:
            raise ConfigError(
                f"{_field(where, 'vehicles')}: {v!r} is not a follower index in 1..{n_vehicles - 1}"
            )
    start_or_none = number_field(data, "start_s", where, required=True)
    assert start_or_none is not None  # required: _number raised otherwise
    start = start_or_none
    if start < 0:
        raise ConfigError(f"{_field(where, 'start_s')}: must be >= 0, got {start}")
    end = number_field(data, "end_s", where, required=False)
    if end is not None and end <= start:
        raise ConfigError(f"{_field(where, 'end_s')}: must be > start_s ({start}), got {end}")
    value = number_field(data, "value", where, required=channel == "v2v" and kind in ("fdi", "fdi-offset"))
    window = number_field(data, "window_s", where, required=kind == "replay")
    if kind == "replay" and (window is None or window <= 0 or window > start):
        raise ConfigError(
            f"{_field(where, 'window_s')}: must be > 0 and <= start_s ({start}), got {window}"
        )
    mode = None
    if channel == "v2i" and kind == "fdi":
        if "mode" not in data:
            raise ConfigError(f"{_field(where, 'mode')}: required for a v2i fdi attack")
        try:
            mode = int(mode_lookup(data["mode"]))
        except ConfigError as err:
            raise ConfigError(f"{_field(where, 'mode')}: {err}") from None
    return Attack(str(channel), str(kind), tuple(sorted(set(vehicles))), start, end, value, mode, window)

