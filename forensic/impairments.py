"""Impairments of a real recording: sensor noise and bias, a slow disturbance, V2V loss,
V2V/V2I latency and stamp jitter (docs/trace-format.md, "Impairments").

:class:`Impairments` is the frozen description (named grades :data:`GRADES`, field-by-field
overrides from a scenario's ``[impairments]`` table or ``--impair FIELD=VALUE,...``);
:func:`forensic.impairment_draws.draw_impairments` draws one run's realisation from the run's
seed, so the single-run simulator and the batched one see the same numbers. Each component has its own random
stream (``SeedSequence([seed, STREAM, component])``): switching one component on or off does
not change the others' draws, and the process uncertainty of :class:`forensic.scenarios.Uncertainty`
keeps its own stream, so the clean grade is the simulator without impairments bit for bit.

How each component acts (the simulator's rules, shared with :mod:`forensic.batch`; the draws
and the error algebra are in :mod:`forensic.impairment_draws`):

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

from forensic.errors import ConfigError, UsageError

LOSS_MODELS = ("iid", "gilbert-elliott")
LOSS_POLICIES = ("hold", "drop")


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
    """``impairments.noise_gap_m`` in a file (a dotted place: names joined by dots),
    ``impairment overrides noise_gap_m`` for any other place (told in words, or the flag the
    CLI passes as the place: ``--impair noise_gap_m``)."""
    return f"{where}.{key}" if all(part.isidentifier() for part in where.split(".")) else f"{where} {key}"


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
