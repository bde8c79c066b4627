"""Impairments of a real recording: sensor noise and bias, a slow disturbance, V2V loss,
V2V/V2I latency and stamp jitter (docs/trace-format.md, "Impairments").

:class:`Impairments` is the frozen description (named grades :data:`GRADES`, field-by-field
overrides from a scenario's ``[impairments]`` table or ``--impair FIELD=VALUE,...``);
:func:`draw_impairments` draws one run's realisation from the run's seed, so the single-run
simulator and the batched one see the same numbers. Each component has its own random
stream (``SeedSequence([seed, STREAM, component])``): switching one component on or off does
not change the others' draws, and the process uncertainty of :class:`forensic.scenarios.Uncertainty`
keeps its own stream, so the clean grade is the simulator without impairments bit for bit.

How each component acts (the simulator's rules, shared with :mod:`forensic.batch`):

- *measurement error* (white noise ``noise_*`` plus a constant ``bias_*``, per channel: gap m,
  speed m/s, acceleration m/s^2, position m) is on every recorded value, and the
  controller of a follower acts on the same measured values: its own gap, speed and
  acceleration and its predecessor's speed and acceleration enter the CACC law with their
  errors (held over the sample step), while the true state evolves with the control so
  computed. Ground-truth columns stay true values.
- *disturbance* (``disturbance_mps2``, ``disturbance_tau_s``): a first-order Gauss-Markov
  acceleration ``d`` per follower (road grade, wind), stationary std ``disturbance_mps2``,
  correlation time ``disturbance_tau_s``; the drive tracks ``u + d`` through the engine lag
  (``da/dt = (u + d - a) / Sigma``).
- *V2V*: the message of sample ``j`` leaves the predecessor at ``t_j`` and arrives
  ``v2v_latency_s`` later, unless lost (i.i.d. or Gilbert-Elliott bursts, rate ``v2v_loss``,
  mean burst ``v2v_burst_s``); the controller holds the last message received over the
  step (``v2v_loss_policy = hold``) or drops the feed-forward term in a sample without a
  message (``drop``).
- *V2I*: the mode command arrives ``v2i_latency_s`` late; the vehicle runs the mode it has.
- *stamp jitter*: every recorded stamp is off by a uniform error in ``[-jitter_s, jitter_s]``;
  a reception is never stamped after the state sample whose controller used it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
from scipy.signal import lfilter

from forensic.errors import ConfigError, UsageError
from forensic.trace_values import NS_PER_S

#: Entropy word separating the impairment streams from the uncertainty's.
STREAM = 0x1A9E
#: Measurement channels in the order of the error arrays' last axis.
CHANNELS = ("gap", "speed", "accel", "pos")
LOSS_MODELS = ("iid", "gilbert-elliott")
LOSS_POLICIES = ("hold", "drop")
_COMPONENT = {"noise_gap": 1, "noise_speed": 2, "noise_accel": 3, "noise_pos": 4,
              "disturbance": 5, "loss": 6, "jitter_state": 7, "jitter_v2v": 8, "jitter_v2i": 9}


@dataclass(frozen=True)
class Impairments:
    """What a real recording adds to a drive (module docstring for how each acts).

    Attributes:
        grade: the named grade these values start from (:data:`GRADES`).
        noise_gap_m, noise_speed_mps, noise_accel_mps2, noise_pos_m: white measurement
            noise, standard deviation per channel.
        bias_gap_m, bias_speed_mps, bias_accel_mps2, bias_pos_m: constant sensor bias per
            channel (the same on every vehicle).
        disturbance_mps2: stationary std of the Gauss-Markov acceleration disturbance.
        disturbance_tau_s: its correlation time, s (> 0).
        v2v_loss: long-run fraction of V2V messages lost, in [0, 0.9].
        v2v_loss_model: ``iid`` or ``gilbert-elliott`` (bursts).
        v2v_burst_s: mean length of a loss burst, s (Gilbert-Elliott; at least one message).
        v2v_latency_s, v2i_latency_s: transport latency of a V2V message and of a mode
            command, s.
        jitter_s: half-width of the uniform error on every recorded stamp, s (a vehicle's
            stamps never go backwards: see :func:`jittered_stamps`).
        v2v_loss_policy: what a controller does without a fresh V2V message: ``hold`` the
            last one or ``drop`` the feed-forward term.
    """

    grade: str = "clean"
    noise_gap_m: float = 0.0
    noise_speed_mps: float = 0.0
    noise_accel_mps2: float = 0.0
    noise_pos_m: float = 0.0
    bias_gap_m: float = 0.0
    bias_speed_mps: float = 0.0
    bias_accel_mps2: float = 0.0
    bias_pos_m: float = 0.0
    disturbance_mps2: float = 0.0
    disturbance_tau_s: float = 20.0
    v2v_loss: float = 0.0
    v2v_loss_model: str = "gilbert-elliott"
    v2v_burst_s: float = 0.3
    v2v_latency_s: float = 0.0
    v2i_latency_s: float = 0.0
    jitter_s: float = 0.0
    v2v_loss_policy: str = "hold"

    def validate(self, where: str = "impairments") -> None:
        """Raises:
            ConfigError: naming the field out of range.
        """
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _TEXT:
                if v not in _TEXT[f.name]:
                    raise ConfigError(f"{_at(where, f.name)}: expected one of {list(_TEXT[f.name])}, got {v!r}")
                continue
            if not (math.isfinite(v) and (v >= 0 or f.name.startswith("bias_"))):
                raise ConfigError(f"{_at(where, f.name)}: expected a finite number >= 0, got {v!r}")
        if not self.disturbance_tau_s > 0:
            raise ConfigError(f"{_at(where, 'disturbance_tau_s')}: must be > 0, got {self.disturbance_tau_s!r}")
        if self.v2v_loss > 0.9:
            raise ConfigError(f"{_at(where, 'v2v_loss')}: must be at most 0.9, got {self.v2v_loss!r}")
        if self.v2v_burst_s <= 0:
            raise ConfigError(f"{_at(where, 'v2v_burst_s')}: must be > 0, got {self.v2v_burst_s!r}")
        for name in ("v2v_latency_s", "v2i_latency_s", "jitter_s"):
            if getattr(self, name) > 10.0:
                raise ConfigError(f"{_at(where, name)}: at most 10 s, got {getattr(self, name)!r}")

    @property
    def is_clean(self) -> bool:
        """No component is active (the simulator then runs its unimpaired path)."""
        return all(getattr(self, n) == 0 for n in _ACTIVE)

    def overrides(self) -> dict[str, Any]:
        """Fields that differ from the named grade's values."""
        base = GRADES.get(self.grade, CLEAN)
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name != "grade" and getattr(self, f.name) != getattr(base, f.name)}

    @property
    def label(self) -> str:
        """``mid``, or ``mid+noise_gap_m=0.3`` with overrides."""
        extra = ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.overrides().items())
        return f"{self.grade}+{extra}" if extra else self.grade

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["label"] = self.label
        return d


def _at(where: str, key: str) -> str:
    """``impairments.noise_gap_m`` in a file (a dotted place), ``impairment overrides
    noise_gap_m`` for a place told in words (the CLI tells its flag: ``--impair noise_gap_m``)."""
    return f"{where} {key}" if where.startswith("--") or " " in where else f"{where}.{key}"


_TEXT: dict[str, tuple[str, ...]] = {"grade": (), "v2v_loss_model": LOSS_MODELS, "v2v_loss_policy": LOSS_POLICIES}
_ACTIVE = ("noise_gap_m", "noise_speed_mps", "noise_accel_mps2", "noise_pos_m", "bias_gap_m",
           "bias_speed_mps", "bias_accel_mps2", "bias_pos_m", "disturbance_mps2", "v2v_loss",
           "v2v_latency_s", "v2i_latency_s", "jitter_s")

CLEAN = Impairments()
#: Where errors place an impairment grade and the per-field overrides when the caller names
#: no place (a scenario file says ``impairments``; the CLI passes its flags).
GRADE_PLACE = "impairment grade"
OVERRIDES_PLACE = "impairment overrides"
#: Named grades (docs/trace-format.md has the table): ``mid`` is a typical production sensor
#: set (radar gap, IMU, GNSS, DSRC/C-V2X link); ``low`` about half of it; ``high`` about double.
GRADES: dict[str, Impairments] = {
    "clean": CLEAN,
    "low": Impairments("low", 0.075, 0.05, 0.05, 0.25, 0.0, 0.0, 0.01, 0.0, 0.005, 20.0, 0.04,
                       "gilbert-elliott", 0.15, 0.025, 0.025, 0.0025),
    "mid": Impairments("mid", 0.15, 0.1, 0.1, 0.5, 0.0, 0.0, 0.02, 0.0, 0.01, 20.0, 0.08,
                       "gilbert-elliott", 0.3, 0.05, 0.05, 0.005),
    "high": Impairments("high", 0.3, 0.2, 0.2, 1.0, 0.0, 0.0, 0.04, 0.0, 0.02, 20.0, 0.16,
                        "gilbert-elliott", 0.6, 0.1, 0.1, 0.01),
}
_TEXT["grade"] = tuple(GRADES)
FIELD_NAMES = tuple(f.name for f in fields(Impairments) if f.name != "grade")


def grade(name: str, where: str = GRADE_PLACE) -> Impairments:
    """A named grade.

    Raises:
        ConfigError: unknown name.
    """
    if name not in GRADES:
        raise ConfigError(f"{where}: unknown impairment grade {name!r}; known: {', '.join(GRADES)}")
    return GRADES[name]


def with_fields(base: Impairments, values: dict[str, Any], where: str) -> Impairments:
    """``base`` with some fields replaced, each validated.

    Args:
        base: the starting impairments (a grade).
        values: field name -> value (numbers, or the text of ``v2v_loss_model`` /
            ``v2v_loss_policy``).
        where: the place for error messages (``impairments`` in a TOML file,
            :data:`OVERRIDES_PLACE`, or the CLI's flag).

    Raises:
        ConfigError: an unknown field or a bad value, naming it.
    """
    clean: dict[str, Any] = {}
    for key, v in values.items():
        if key not in FIELD_NAMES:
            raise ConfigError(f"{_at(where, key)}: unknown field (known: grade, {', '.join(FIELD_NAMES)})")
        if key in _TEXT:
            if v not in _TEXT[key]:
                raise ConfigError(f"{_at(where, key)}: expected one of {list(_TEXT[key])}, got {v!r}")
            clean[key] = v
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{_at(where, key)}: expected a number, got {v!r}")
        clean[key] = float(v)
    out = replace(base, **clean)
    out.validate(where)
    return out


def from_table(data: Any, where: str = "impairments") -> Impairments:
    """The ``[impairments]`` table of a scenario: ``grade`` (default ``clean``) plus fields.

    Raises:
        ConfigError: naming the field.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table")
    name = data.get("grade", "clean")
    if not isinstance(name, str):
        raise ConfigError(f"{_at(where, 'grade')}: expected a grade name ({', '.join(GRADES)}), got {name!r}")
    base = grade(name, f"{where}.grade")
    return with_fields(base, {k: v for k, v in data.items() if k != "grade"}, where)


def parse_overrides(text: str, option: str = OVERRIDES_PLACE) -> dict[str, Any]:
    """``FIELD=VALUE,FIELD=VALUE`` -> a field mapping (numbers parsed, text kept).

    Raises:
        ConfigError: an item without ``=`` or a number that does not parse.
    """
    out: dict[str, Any] = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise ConfigError(f"{option}: expected FIELD=VALUE[,FIELD=VALUE...], got {item!r}")
        if key in _TEXT:
            out[key] = value
            continue
        try:
            out[key] = float(value)
        except ValueError:
            raise ConfigError(f"{option}: {key}={value!r} is not a number") from None
    if not out:
        raise ConfigError(f"{option}: expected FIELD=VALUE[,FIELD=VALUE...], got {text!r}")
    return out


def resolve(grades: str | None, overrides: str | None, option: str = GRADE_PLACE,
            overrides_option: str = OVERRIDES_PLACE) -> list[Impairments]:
    """The impairments asked for on a command line: a comma-separated list of grades (default
    ``clean``), each with the overrides (``FIELD=VALUE,...``); ``option`` and
    ``overrides_option`` name the two in errors (the CLI passes its flags).

    Raises:
        ConfigError: an unknown grade or override.
    """
    names = [s.strip() for s in (grades or "clean").split(",") if s.strip()] or ["clean"]
    values = parse_overrides(overrides, overrides_option) if overrides else {}
    out = [with_fields(grade(g, option), values, overrides_option) for g in names]
    labels = [imp.label for imp in out]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{option}: a grade is listed twice ({','.join(names)})")
    return out


def one_impairment(base: Impairments, grade_name: str | None, overrides: str | None,
                   option: str = GRADE_PLACE, overrides_option: str = OVERRIDES_PLACE) -> Impairments:
    """One run's impairments from command-line options: ``grade_name`` replaces ``base``
    (a scenario's own), then the overrides apply; ``option`` and ``overrides_option`` name
    the two in errors (the CLI passes its flags).

    Raises:
        ConfigError: a list of grades, an unknown grade or a bad override.
    """
    if grade_name is not None and "," in grade_name:
        raise UsageError(f"{option}: one grade here, got {grade_name!r}")
    start = base if grade_name is None else grade(grade_name.strip(), option)
    return with_fields(start, parse_overrides(overrides, overrides_option) if overrides else {}, overrides_option)


#: Help text of the ``--impair`` option.
IMPAIR_HELP = ("Per-field overrides on top of the grade, FIELD=VALUE[,FIELD=VALUE...] with the field names "
               "of the scenario's [impairments] table, e.g. noise_gap_m=0.15,noise_accel_mps2=0.1,v2v_loss=0 "
               "(docs/trace-format.md, \"Impairments\").")


# ----------------------------------------------------------------------------- draws


@dataclass
class ImpairmentDraws:
    """One run's realisation on the grid ``t_k = k dt``, k = 0..K-1, n followers.

    Attributes:
        meas_err: (K, n+1, 4) measurement error (noise + bias) of gap, speed, accel, pos
            per vehicle (column 0 the leader; its gap error unused).
        disturbance: (K, n) acceleration disturbance of each follower, m/s^2.
        v2v_sent: (K, n) index of the V2V message (the sender's sample) that arrives in
            sample k at follower i (column i-1), -1: none (lost, or not arrived yet).
        v2v_held: (K, n) index of the last message received at or before sample k, -1: none.
        v2v_lag: samples between sending and the first sample that can use a message.
        v2i_lag: the same for mode commands.
        jitter_state_ns, jitter_v2v_ns, jitter_v2i_ns: (K, n+1), (K, n), (K, n) stamp errors, ns.
    """

    meas_err: np.ndarray
    disturbance: np.ndarray
    v2v_sent: np.ndarray
    v2v_held: np.ndarray
    v2v_lag: int
    v2i_lag: int
    jitter_state_ns: np.ndarray
    jitter_v2v_ns: np.ndarray
    jitter_v2i_ns: np.ndarray


def _rng(seed: int, component: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), STREAM, _COMPONENT[component]]))


def lag_steps(latency_s: float, dt_s: float) -> int:
    """Samples from sending at ``t_j`` to the first sample ``t_k >= t_j + latency``."""
    return int(math.ceil(latency_s / dt_s - 1e-9)) if latency_s > 0 else 0


def gauss_markov(rng: np.random.Generator, std: float, tau_s: float, dt_s: float, shape: tuple[int, int]) -> np.ndarray:
    """First-order Gauss-Markov process, exact discretisation, started stationary.

    ``d_{k+1} = phi d_k + std sqrt(1 - phi^2) eta_k``, ``phi = exp(-dt / tau)``.

    Args:
        shape: (K, m) samples by independent processes.

    Returns:
        (K, m) array with stationary std ``std``.
    """
    K, m = shape
    phi = math.exp(-dt_s / tau_s)
    eta = rng.standard_normal((K, m))
    eta[1:] *= std * math.sqrt(1.0 - phi * phi)
    eta[0] *= std
    # d_k = phi d_{k-1} + eta_k as a linear filter, vectorised over processes.
    return lfilter([1.0], [1.0, -phi], eta, axis=0)


def loss_mask(rng: np.random.Generator, rate: float, model: str, burst_s: float, dt_s: float,
              shape: tuple[int, int]) -> np.ndarray:
    """Lost messages, (K, m) bool.

    ``iid``: each message is lost with probability ``rate``. ``gilbert-elliott``: a two-state
    Markov chain per link, every message lost in the bad state and none in the good one;
    bad sojourns are geometric with mean ``max(burst_s / dt, 1)`` messages and the good ones
    are set so that the stationary lost fraction is ``rate``; the chain starts stationary.
    """
    K, m = shape
    if rate <= 0:
        return np.zeros(shape, dtype=bool)
    if model == "iid":
        return rng.random(shape) < rate
    mean_bad = max(burst_s / dt_s, 1.0)
    p_bg = 1.0 / mean_bad
    p_gb = min(rate / (1.0 - rate) * p_bg, 1.0)
    out = np.zeros(shape, dtype=bool)
    for col in range(m):
        bad = bool(rng.random() < rate)
        k = 0
        while k < K:
            # Enough sojourns for the rest of the run in one draw, then more if needed.
            n_pairs = max(8, int(2 * (K - k) * p_gb * p_bg / (p_gb + p_bg)) + 8)
            g = rng.geometric(p_gb, n_pairs)
            b = rng.geometric(p_bg, n_pairs)
            seq = np.empty(2 * n_pairs, dtype=np.int64)
            if bad:
                seq[0::2], seq[1::2] = b, g
            else:
                seq[0::2], seq[1::2] = g, b
            ends = k + np.cumsum(seq)
            starts = ends - seq
            flags = np.zeros(2 * n_pairs, dtype=bool)
            flags[(0 if bad else 1)::2] = True
            for s, e in zip(starts[flags], ends[flags], strict=True):
                if s >= K:
                    break
                out[s:min(e, K), col] = True
            k = int(ends[-1])
    return out


def draw_impairments(imp: Impairments, seed: int, steps: int, n: int, dt_s: float) -> ImpairmentDraws:
    """Draw one run's impairments (module docstring; deterministic per seed).

    Args:
        imp: the impairments.
        seed: the run's seed.
        steps: K samples.
        n: followers.
        dt_s: sample step, s.
    """
    K = steps
    err = np.zeros((K, n + 1, 4))
    for c, ch in enumerate(CHANNELS):
        std = getattr(imp, f"noise_{ch}_{_UNIT[ch]}")
        if std > 0:
            err[:, :, c] = std * _rng(seed, f"noise_{ch}").standard_normal((K, n + 1))
        bias = getattr(imp, f"bias_{ch}_{_UNIT[ch]}")
        if bias != 0:
            err[:, :, c] += bias
    err[:, 0, 0] = 0.0  # the leader has no gap
    dist = np.zeros((K, n))
    if imp.disturbance_mps2 > 0:
        dist = gauss_markov(_rng(seed, "disturbance"), imp.disturbance_mps2, imp.disturbance_tau_s, dt_s, (K, n))
    lost = loss_mask(_rng(seed, "loss"), imp.v2v_loss, imp.v2v_loss_model, imp.v2v_burst_s, dt_s, (K, n))
    lag = lag_steps(imp.v2v_latency_s, dt_s)
    j = np.arange(K)[:, None] - lag  # message arriving in sample k
    sent = np.where(j >= 0, np.broadcast_to(j, (K, n)), -1)
    ok = sent >= 0
    ok[ok] = ~lost[sent[ok], np.nonzero(ok)[1]]
    sent = np.where(ok, sent, -1)
    held = np.maximum.accumulate(sent, axis=0)
    jit = []
    for name, shape in (("jitter_state", (K, n + 1)), ("jitter_v2v", (K, n)), ("jitter_v2i", (K, n))):
        if imp.jitter_s > 0:
            jit.append(np.round(_rng(seed, name).uniform(-imp.jitter_s, imp.jitter_s, shape) * NS_PER_S).astype(np.int64))
        else:
            jit.append(np.zeros(shape, dtype=np.int64))
    return ImpairmentDraws(err, dist, sent, held, lag, lag_steps(imp.v2i_latency_s, dt_s), *jit)


_UNIT = {"gap": "m", "speed": "mps", "accel": "mps2", "pos": "m"}


def jittered_stamps(t_ns: np.ndarray, jitter_ns: np.ndarray) -> np.ndarray:
    """Recorded stamps of K samples: ``t_k + jitter``, never before ``t_0`` and strictly
    increasing per column (a recorder's clock does not go backwards: a stamp that would
    fall at or before the previous one is 1 ns after it).

    Args:
        t_ns: (K,) nominal sample times, ns.
        jitter_ns: (K, m) stamp errors, ns.

    Returns:
        (K, m) int64 stamps within ``[t_k - jitter, t_k + jitter]``.
    """
    k = np.arange(t_ns.size, dtype=np.int64)[:, None]
    raw = np.maximum(t_ns[:, None] + jitter_ns, t_ns[0])
    return k + np.maximum.accumulate(raw - k, axis=0)


def control_error_matrix(model: Any, modes: tuple[int, ...]) -> np.ndarray:
    """How measurement errors enter the platoon's dynamics (only the CACC law's row).

    The error vector is ``m = [e_v0, e_a0, e_h1, e_v1, e_a1, ..., e_hn, e_vn, e_an]``
    (2 + 3n): follower i's law sees its own ``(h, v, a)`` with their errors (row 3 of
    ``A_alpha``) and its predecessor's ``(v, a)`` with theirs (row 3 of ``D``).

    Args:
        model: the :class:`forensic.model.PlatoonModel`.
        modes: (n,) the mode each follower runs.

    Returns:
        E of shape (2+4n, 2+3n), to be used as ``dX/dt = A X + B w + E m``.
    """
    from forensic.model import matrices_for

    n = len(modes)
    E = np.zeros((2 + 4 * n, 2 + 3 * n))
    for i in range(1, n + 1):
        o = 2 + 4 * (i - 1)
        M = matrices_for(model, modes[i - 1], i)
        own = 2 + 3 * (i - 1)
        E[o + 3, own:own + 3] = M.A[3, :3]
        prev = (0, 1) if i == 1 else (2 + 3 * (i - 2) + 1, 2 + 3 * (i - 2) + 2)
        E[o + 3, prev[0]] += M.D[3, 1]
        E[o + 3, prev[1]] += M.D[3, 2]
    return E


def control_errors(meas_err: np.ndarray) -> np.ndarray:
    """(..., K, n+1, 4) measurement errors -> (..., K, 2+3n) error vectors ``m`` of
    :func:`control_error_matrix`."""
    lead = meas_err[..., 0, 1:3]
    fol = meas_err[..., 1:, :3]
    return np.concatenate([lead, fol.reshape(*fol.shape[:-2], -1)], axis=-1)


def jitter_shift(x: np.ndarray, delta_s: np.ndarray, dt_s: float) -> np.ndarray:
    """What a common-grid resampling of jittered stamps reads at ``t_k``, to first order.

    A value measured at ``t_k`` but stamped ``t_k + delta`` reads, at ``t_k``, about
    ``x_k - delta dx/dt`` (central difference; one-sided at the ends).

    Args:
        x: (..., K, m) series along axis -2.
        delta_s: stamp errors, broadcastable to ``x``, s.
    """
    slope = np.gradient(x, dt_s, axis=-2)
    return x - delta_s * slope
