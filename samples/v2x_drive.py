"""Simulated platoon drives whose followers use a real V2X payload (for ``generate_v2x.py``).

The platoon is the paper's (forensic.model, exact ZOH steps), except for what each follower's
feed-forward term uses: the value it *received* from its predecessor, decoded from the
message as the ingester will decode it:

- ``acceleration``: the predecessor's measured acceleration (BSM ``accel_set.longitudinal``
  or CAM ``longitudinal_acceleration``), quantised to the format's LSB;
- ``speed_command``: CARMA's STATUS ``CMDSPEED``, written by the sender as
  ``SPEED + SPEED_COMMAND_TIME_S * u`` (its measured speed plus its control over the
  speed-loop time constant), so ``(CMDSPEED - SPEED) / SPEED_COMMAND_TIME_S`` gives back ``u``.

A message of step ``k`` is generated shortly before the sample (``generate_v2x.LEAD_NS``) and
carries the sender's state of step ``k``; it arrives 5-25 ms later (seeded), before the
receiver's own sample, so the receiver's row ``k`` holds the value its controller used in step ``k``. Attacks act on what one follower
receives: ``fdi-offset`` (a value added to the payload), ``replay`` (the predecessor's
message of ``window_s`` earlier, re-sent whole), ``inject`` (a forged message with its own
value, received after the genuine one in each sample).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from forensic.model import PlatoonModel, discretize  # noqa: E402
from forensic.profiles import builtin_profile  # noqa: E402
from forensic.simulator import _system  # noqa: E402

#: The speed-loop time constant of the speed-command encoding, s (forensic.replay uses the same).
SPEED_COMMAND_TIME_S = 1.0
#: The latency range, ns.
LATENCY_NS = (5_000_000, 25_000_000)


@dataclass
class Attack:
    """What follower ``vehicle`` receives from its predecessor from ``start_s`` on."""

    kind: str  # fdi-offset, replay, inject
    vehicle: int
    start_s: float
    value: float = 0.0
    window_s: float = 5.0


@dataclass
class Drive:
    """A simulated drive: (K,) times, (K, n+1) states, what each follower received and used.

    Attributes:
        t_s: sample times from 0. x_m, v_mps, a_mps2, u_mps2: (K, n+1) front-bumper position,
            speed, acceleration, control (``u_0 = a_0``).
        rx_src: (K, n) the step whose message of the predecessor follower i received in step
            k (``k`` itself, an older step under replay), or -1 for a forged message.
        rx_value: (K, n) the payload value the follower's controller used.
        latency_ns: (K, n+1, n+1) latency of the message of sender j to receiver i at step k.
    """

    payload: str
    t_s: np.ndarray
    x_m: np.ndarray
    v_mps: np.ndarray
    a_mps2: np.ndarray
    u_mps2: np.ndarray
    rx_src: np.ndarray
    rx_value: np.ndarray
    latency_ns: np.ndarray
    attack: Attack | None
    model: PlatoonModel = field(default_factory=PlatoonModel)

    @property
    def n_vehicles(self) -> int:
        return self.x_m.shape[1]


def quantize(value: float, lsb: float) -> float:
    """The value as a receiver decodes it from an integer field of this LSB."""
    return round(value / lsb) * lsb


def cmd_speed(v: float, u: float) -> float:
    """CMDSPEED as the sender formats it (6 significant digits, like boost's ``%N%``)."""
    return float(f"{v + SPEED_COMMAND_TIME_S * u:.6g}")


def speed_str(v: float) -> float:
    return float(f"{v:.6g}")


def at(arr: np.ndarray, k: int, j: int, lead_s: float, dt: float) -> float:
    """``arr[:, j]`` at ``t_k - lead_s``, linear between steps k-1 and k (step 0 held before)."""
    if k == 0 or lead_s <= 0:
        return float(arr[k, j])
    w = lead_s / dt
    return float((1.0 - w) * arr[k, j] + w * arr[k - 1, j])


def decode(payload: str, lsb: float, a: float, u: float, v: float) -> float:
    """The payload value a receiver's controller gets for sender state (a, u, v)."""
    if payload == "acceleration":
        return quantize(a, lsb)
    return (cmd_speed(v, u) - speed_str(v)) / SPEED_COMMAND_TIME_S


def simulate_drive(payload: str, n_vehicles: int, duration_s: float, attack: Attack | None, seed: int,
                   lsb: float = 0.01, rate_hz: float = 10.0, hold: dict[int, set[int]] | None = None,
                   lead_s: tuple[float, ...] = ()) -> Drive:
    """Simulate the drive (module docstring); deterministic for a seed.

    ``hold``: follower -> steps whose payload was unavailable; its controller holds the last value.
    ``lead_s``: per vehicle, how long before the sample its messages are generated; a message
    carries the sender's state at that time (linear between steps).
    """
    hold = hold or {}
    model = PlatoonModel(vehicle_length_m=5.0)
    n = n_vehicles - 1
    dt = 1.0 / rate_hz
    steps = int(round(duration_s * rate_hz)) + 1
    t = np.arange(steps) * dt
    v0 = builtin_profile("highway", duration_s + 1.0).speed_at(t)
    a0 = np.zeros(steps)
    a0[:-1] = np.diff(v0) / dt
    A, B = _system(model, (1,) * n, (0,) * n)
    Ad, Bd = discretize(A, B, dt)
    x = np.zeros(2 + 4 * n)
    x[1] = v0[0]
    for i in range(1, n + 1):
        x[2 + 4 * (i - 1):2 + 4 * i] = (model.equilibrium_gap_m(v0[0], 1), v0[0], 0.0, 0.0)
    K = steps
    X = np.zeros((K, n + 1))
    V, Acc, U = np.zeros((K, n + 1)), np.zeros((K, n + 1)), np.zeros((K, n + 1))
    rx_src = np.tile(np.arange(K)[:, None], (1, n))
    rx_value = np.zeros((K, n))
    for k in range(K):
        V[k, 0], Acc[k, 0], U[k, 0] = x[1], a0[k], a0[k]
        X[k, 0] = x[0]
        for i in range(1, n + 1):
            o = 2 + 4 * (i - 1)
            X[k, i] = X[k, i - 1] - x[o] - model.vehicle_length_m
            V[k, i], Acc[k, i], U[k, i] = x[o + 1], x[o + 2], x[o + 3]
        ext = np.zeros(n)
        for i in range(1, n + 1):
            src = k
            lead = lead_s[i - 1] if lead_s else 0.0

            def sent(step: int, j: int = i - 1, lead: float = lead) -> float:
                return decode(payload, lsb, at(Acc, step, j, lead, dt), at(U, step, j, lead, dt),
                              at(V, step, j, lead, dt))

            val = sent(k)
            if attack is not None and attack.vehicle == i and t[k] >= attack.start_s - 1e-9:
                if attack.kind == "fdi-offset":
                    val += attack.value
                elif attack.kind == "replay":
                    src = k - int(round(attack.window_s * rate_hz))
                    val = sent(src)
                elif attack.kind == "inject":
                    src = -1
                    val = attack.value
            if k in hold.get(i, ()) and k > 0:
                val = rx_value[k - 1, i - 1]
            rx_src[k, i - 1] = src
            rx_value[k, i - 1] = val
            ext[i - 1] = val
        if k == K - 1:
            break
        w = np.concatenate(([a0[k], 1.0], ext, np.zeros(n), np.zeros(n)))
        x = Ad @ x + Bd @ w
    rng = np.random.default_rng(seed)
    latency = rng.integers(LATENCY_NS[0], LATENCY_NS[1], size=(K, n + 1, n + 1))
    return Drive(payload, t, X, V, Acc, U, rx_src, rx_value, latency, attack, model)


def road_point(s_m: float, lat0: float = 42.2808, lon0: float = -83.7430, heading_deg: float = 30.0) -> tuple[float, float]:
    """Lat/lon of a point ``s_m`` along a straight road from (lat0, lon0) at ``heading_deg``."""
    from ingest.units import local_m_to_latlon

    h = math.radians(heading_deg)
    return local_m_to_latlon(s_m * math.sin(h), s_m * math.cos(h), lat0, lon0)
