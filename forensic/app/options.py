"""``ReplayOptions``: every option of a replay, typed, shared by ``replay``, ``report`` and ``audit``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from forensic.errors import ConfigError
from forensic.kinds import IsolatorStart, LossPolicy, Variant, parse
from forensic.model import PlatoonModel
from forensic.observer import DEFAULT_VARIANT, BankConfig
from forensic.self_calibration import SelfCalibrationOptions

#: Longest step between samples that is not a data gap, s (the ``--gap`` default).
DEFAULT_GAP_S = 1.0


@dataclass(frozen=True)
class ReplayOptions:
    """How to replay a trace (the options of ``forensic replay`` and ``forensic audit``).

    Attributes:
        variant: scheme variant of the observer bank.
        gains: a gains file from ``forensic design`` (None: the paper's gains).
        thresholds: a thresholds file from ``forensic calibrate`` (None: the paper's).
        j_ds: V2X detection threshold on ``r_c``, m^2 (overrides ``thresholds``).
        j_is: V2I isolation threshold on ``|psi|``, m (overrides ``thresholds``).
        mode: the mode (name or index) where the trace has no ``mode_ref``.
        gap_s: longest step between samples that is not a data gap, s.
        isolator_start: the isolator's state at the V2X flag (None: the variant's default).
        v2v_loss: what a vehicle does while V2V messages are lost (None: the variant's default).
        threshold_policy: ``auto`` (thresholds derived for a noisy log, the variant's on a
            clean one), ``calibrated`` (always derived) or ``fixed`` (never);
            docs/observer-bank.md, "Thresholds derived for each log".
        false_alarms_per_hour: the derived thresholds' target, false alarms per vehicle-hour.
        model: a platoon model file (``forensic identify``'s MODEL.json; None: the trace's
            recorded model, else the paper's).
    """

    variant: Variant = Variant(DEFAULT_VARIANT)
    gains: Path | None = None
    thresholds: Path | None = None
    j_ds: float | None = None
    j_is: float | None = None
    mode: str | None = None
    gap_s: float = DEFAULT_GAP_S
    isolator_start: IsolatorStart | None = None
    v2v_loss: LossPolicy | None = None
    threshold_policy: str = "auto"
    false_alarms_per_hour: float = 0.3
    model: Path | None = None

    @classmethod
    def parse(cls, variant: str = DEFAULT_VARIANT, gains: Path | None = None, thresholds: Path | None = None,
              j_ds: float | None = None, j_is: float | None = None, mode: str | None = None,
              gap_s: float = DEFAULT_GAP_S, isolator_start: str | None = None,
              v2v_loss: str | None = None, threshold_policy: str = "auto",
              false_alarms_per_hour: float = 0.3, model: Path | None = None) -> ReplayOptions:
        """Options from plain values (as typed on a command line).

        Raises:
            ConfigError: an unknown variant, isolator start or loss policy, or a step
                length that is not positive.
        """
        if not gap_s > 0:
            raise ConfigError(f"gap {gap_s!r} s: expected a positive step length")
        from forensic.self_calibration import POLICIES

        if threshold_policy not in POLICIES:
            raise ConfigError(f"threshold policy {threshold_policy!r}: expected one of {', '.join(POLICIES)}")
        if not (false_alarms_per_hour > 0 and false_alarms_per_hour < float("inf")):
            raise ConfigError(f"false alarms per hour {false_alarms_per_hour!r}: expected a number > 0")
        return cls(variant=parse(Variant, variant, "variant"), gains=gains, thresholds=thresholds,
                   j_ds=j_ds, j_is=j_is, mode=mode, gap_s=float(gap_s),
                   isolator_start=None if isolator_start is None else parse(IsolatorStart, isolator_start,
                                                                            "isolator start"),
                   v2v_loss=None if v2v_loss is None else parse(LossPolicy, v2v_loss, "V2V loss policy",
                                                                         "V2V loss policies"),
                   threshold_policy=threshold_policy, false_alarms_per_hour=float(false_alarms_per_hour),
                   model=model)

    def input_files(self) -> list[tuple[str, Path]]:
        """``(role, path)`` of the files these options read (gains, thresholds, model)."""
        return [(role, p) for role, p in (("gains", self.gains), ("thresholds", self.thresholds),
                                          ("model", self.model)) if p is not None]

    def platoon_model(self, recorded: PlatoonModel, has_recorded: bool) -> tuple[PlatoonModel, dict[str, Any]]:
        """The model to replay with and where it comes from: the model file, else the
        trace's recorded model, else the paper's default (``source``: ``file``, ``trace``,
        ``default``).

        Raises:
            ConfigError: an unreadable or invalid model file (named, with the place).
        """
        if self.model is not None:
            from forensic.model import load_model_file

            model, info = load_model_file(self.model)
            return model, {"source": "file", **info}
        if has_recorded:
            return recorded, {"source": "trace", "identified": False}
        return recorded, {"source": "default", "identified": False,
                          "note": "the paper's default, not identified"}

    def bank_config(self, model: PlatoonModel) -> BankConfig:
        """The observer bank's configuration for a trace's model.

        Raises:
            ConfigError: an invalid gains or thresholds file.
        """
        kwargs: dict[str, Any] = {"variant": str(self.variant), "model": model, "gap_s": self.gap_s,
                                  "isolator_start": None if self.isolator_start is None else str(self.isolator_start),
                                  "v2v_loss": None if self.v2v_loss is None else str(self.v2v_loss)}
        if self.gains is not None:
            from forensic.gains import load_gains

            loaded = load_gains(self.gains, model)
            kwargs["C"] = loaded.C
            kwargs["detector_gains"] = {m: lm[0] for m, lm in loaded.gains.items()}
            kwargs["isolator_gains"] = {m: lm[1] for m, lm in loaded.gains.items()}
        if self.thresholds is not None:
            from forensic.calibration import load_thresholds

            j = load_thresholds(self.thresholds)
            kwargs["J_DS"], kwargs["J_IS"] = j["J_DS"], j["J_IS"]
        if self.j_ds is not None:
            kwargs["J_DS"] = self.j_ds
        if self.j_is is not None:
            kwargs["J_IS"] = self.j_is
        return BankConfig(**kwargs)

    def calibration(self) -> SelfCalibrationOptions:
        """The per-log threshold policy and its target (:mod:`forensic.self_calibration`)."""
        return SelfCalibrationOptions(policy=self.threshold_policy,
                                      false_alarms_per_vehicle_hour=self.false_alarms_per_hour)

    def default_mode(self, model: PlatoonModel) -> int | None:
        """The mode index given by :attr:`mode` (None when not given).

        Raises:
            ConfigError: a mode the model does not know.
        """
        return None if self.mode is None else model.mode_by_name(self.mode).index

    def to_json(self) -> dict[str, Any]:
        """The options as given (paths as strings), for audit summaries."""
        return {"variant": str(self.variant), "gains": None if self.gains is None else str(self.gains),
                "thresholds": None if self.thresholds is None else str(self.thresholds),
                "j_ds": self.j_ds, "j_is": self.j_is, "mode": self.mode, "gap_s": self.gap_s,
                "isolator_start": None if self.isolator_start is None else str(self.isolator_start),
                "v2v_loss": None if self.v2v_loss is None else str(self.v2v_loss),
                "threshold_policy": self.threshold_policy, "false_alarms_per_hour": self.false_alarms_per_hour,
                **({"model": str(self.model)} if self.model is not None else {})}
