"""Followers the model cannot judge: a "not evaluated" verdict instead of a flag
(docs/findings-format.md, "Followers not evaluated"; docs/identification.md).

A residual detector means something only where its model predicts the vehicle to within the
deviations it is meant to detect. Two cases are not judged:

- ``model_does_not_predict``: the follower's law was identified (the replay's model file
  holds an ``identification`` section), and the identified law's fit error in acceleration
  ``E`` (the law's free-run error over 2 s windows, ``fit.free_run_std.accel_mps2``, for
  the logged-inputs fit; the output-error fit's ``fit.residual_std.accel_mps2``) exceeds
  ``max_fit_error_ratio`` times the smallest deviation the detector is meant to detect on
  that vehicle, ``D = max(SPECIFIED_DEVIATION_MPS2, the log's noise-derived smallest
  detectable deviation)``. The noise-derived value is the noise-aware detector's lowest
  threshold (:func:`forensic.findings.smallest_detectable_mps2`), where the replay estimated
  the log's noise; without it ``D`` is the specified 0.2 m/s^2. The ratio is the model
  file's ``judgement.max_fit_error_ratio`` (default :data:`DEFAULT_MAX_FIT_ERROR_RATIO`).
- ``no_test``: the detector made no test on the follower (no ``r_c`` at all, for example
  a log shorter than the noise-aware detector's first test) and raised no flag.

**Judged at a stated sensitivity** (:mod:`forensic.model_uncertainty`). When the model file
states a follower's model uncertainty (``followers.N.model_error``: the identified law's
equation error on its fit segment beyond the noise, which ``forensic identify`` writes), the
noise-aware detector (variant ``control-residual``) takes it into its thresholds, so the
law's own error is not flagged; its threshold is then the follower's smallest detectable
deviation ``X``, and the follower is judged at that sensitivity, which its ``sensitivity``
record states (``X``, the model error, the fit error ``E``). The rule above compares ``E``
with that ``X``. One more case is not judged:

- ``sensitivity_too_low``: ``X`` exceeds the model file's
  ``judgement.max_smallest_detectable_mps2`` (default
  :data:`DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2`, the paper's FDI of 1 m/s^2): a test that
  cannot see the attacks the bank is built for would report "no attack" for nothing.

The observers (``recovered-control``, and ``combined``'s observer part) have one threshold
for the whole platoon and cannot take a follower's model uncertainty: they keep ``D`` of the
first rule (``combined``: 0.2 m/s^2, its observer part's).

A follower not evaluated keeps its events and its residuals; its ``verdict`` is
``not_evaluated``, its ``v2x_detected_s``/``v2i_isolated_s`` are null, and its
``not_evaluated`` record says why and what the detector did (``detector_flagged_s``,
``detector_isolated_s``). The summary's lists and verdict count only the followers judged.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from forensic.errors import ConfigError
from forensic.verdict import NO_V2V_CODE, decide

#: The smallest control deviation the detector is specified to catch, m/s^2 (the same value
#: as :data:`forensic.findings.NOISE_LIMIT_MPS2`).
SPECIFIED_DEVIATION_MPS2 = 0.2
#: Default of ``judgement.max_fit_error_ratio``: a follower is not judged once its
#: identified law's fit error exceeds the smallest deviation to detect (docs/identification.md
#: gives the measurements behind it).
DEFAULT_MAX_FIT_ERROR_RATIO = 1.0

#: Default of ``judgement.max_smallest_detectable_mps2``: a follower judged at a stated
#: sensitivity is not judged once its smallest detectable deviation exceeds the paper's FDI,
#: 1 m/s^2 (docs/identification.md, "Judged at a stated sensitivity", gives the measurements).
DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2 = 1.0

MODEL_CODE = "model_does_not_predict"
NO_TEST_CODE = "no_test"
SENSITIVITY_CODE = "sensitivity_too_low"


def _judgement_value(document: dict[str, Any], where: str, name: str, default: float) -> float:
    block = document.get("judgement")
    if block is None:
        return default
    value = block.get(name, default) if isinstance(block, dict) else block
    if isinstance(value, bool) or not isinstance(value, int | float) or not (0 < value < float("inf")):
        raise ConfigError(f"{where}: judgement.{name}: expected a finite number > 0, got {value!r}")
    return float(value)


def max_fit_error_ratio(document: dict[str, Any], where: str) -> float:
    """The ``judgement.max_fit_error_ratio`` of a model file's document (the default when
    absent).

    Raises:
        ConfigError: not a finite number > 0 (``where`` names the file).
    """
    return _judgement_value(document, where, "max_fit_error_ratio", DEFAULT_MAX_FIT_ERROR_RATIO)


def max_smallest_detectable(document: dict[str, Any], where: str) -> float:
    """The ``judgement.max_smallest_detectable_mps2`` of a model file's document (the
    default when absent).

    Raises:
        ConfigError: not a finite number > 0 (``where`` names the file).
    """
    if not isinstance(document.get("judgement"), dict | None):
        return DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2  # the older scalar form holds the ratio alone
    return _judgement_value(document, where, "max_smallest_detectable_mps2", DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2)


def no_test(r_c: np.ndarray, detected: bool) -> dict[str, Any] | None:
    """The ``not_evaluated`` record of a follower on which no test was made, else None."""
    if detected or np.isfinite(r_c).any():
        return None
    return {"code": NO_TEST_CODE,
            "reason": "no test was made: the detector wrote no residual for this vehicle (a log shorter "
                      "than the detector's first test, or no stretch long enough)"}


def _smallest_detectable(vehicle: dict[str, Any]) -> tuple[float, str]:
    from forensic.findings import smallest_detectable_mps2

    noise = vehicle.get("noise")
    if isinstance(noise, dict) and noise.get("filters"):
        found = smallest_detectable_mps2(noise)
        if found > SPECIFIED_DEVIATION_MPS2:
            return found, "the smallest deviation the log's noise lets the detector see"
    return SPECIFIED_DEVIATION_MPS2, "the smallest deviation the detector is specified to catch"


def fit_error(model_info: dict[str, Any], index: int) -> float | None:
    """Follower ``index``'s identified fit error in acceleration (m/s^2), or None: the law's
    free-run error (``free_run_std``, the logged-inputs fit) where the fit states it, else
    its residual's (the output-error fit's simulation error)."""
    rec = (model_info.get("followers") or {}).get(str(index))
    std = None
    if isinstance(rec, dict):
        std = rec.get("free_run_std") if isinstance(rec.get("free_run_std"), dict) else rec.get("residual_std")
    value = std.get("accel_mps2") if isinstance(std, dict) else None
    return float(value) if isinstance(value, int | float) and np.isfinite(value) else None


def model_error(model_info: dict[str, Any], index: int) -> dict[str, float] | None:
    """Follower ``index``'s stated model uncertainty (``std_mps2``, ``lag1``), or None."""
    rec = (model_info.get("followers") or {}).get(str(index))
    err = rec.get("model_error") if isinstance(rec, dict) else None
    return err if isinstance(err, dict) and isinstance(err.get("std_mps2"), int | float) else None


def _sensitivity(v: dict[str, Any], err: float | None, stated: dict[str, float], bound: float) -> dict[str, Any]:
    """The ``sensitivity`` record of a follower judged with its model uncertainty."""
    from forensic.findings import smallest_detectable_mps2

    x = smallest_detectable_mps2(v["noise"])
    std = float(stated["std_mps2"])
    because = (f"the model's equation error beyond the log's noise on its fit segment is {std:.2f} m/s^2" if err is None
               else f"the model's fit error is {err:.2f} m/s^2 (its equation error beyond the log's noise on the fit "
                    f"segment: {std:.2f} m/s^2)")
    return {"smallest_detectable_mps2": round(x, 6), "model_error_mps2": round(std, 6),
            "model_error_lag1": round(float(stated.get("lag1", 0.0)), 6),
            "fit_error_mps2": None if err is None else round(err, 6), "max_smallest_detectable_mps2": bound,
            "statement": f"judged with smallest detectable deviation {x:.2f} m/s^2 because {because}"}


def judge(doc: dict[str, Any], model_info: dict[str, Any] | None) -> dict[str, Any]:
    """Mark the followers the identified model cannot judge as not evaluated (in place),
    state the sensitivity of those judged with their model uncertainty, and recompute the
    summary; return ``doc``."""
    info = model_info or {}
    if info.get("identified"):
        ratio = float(info.get("max_fit_error_ratio", DEFAULT_MAX_FIT_ERROR_RATIO))
        bound = float(info.get("max_smallest_detectable_mps2", DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2))
        variant = str((doc.get("config") or {}).get("variant", ""))
        for v in doc["vehicles"]:
            if not v.get("monitored") or v.get("verdict") == "not_evaluated":
                continue
            err = fit_error(info, int(v["index"]))
            stated = model_error(info, int(v["index"]))
            if stated is not None and isinstance(v.get("noise"), dict) and v["noise"].get("filters") \
                    and variant != "combined":
                sens = v["sensitivity"] = _sensitivity(v, err, stated, bound)
                limit, what = sens["smallest_detectable_mps2"], "its threshold with the model's stated uncertainty"
                if limit > bound:
                    v["not_evaluated"] = {
                        "code": SENSITIVITY_CODE,
                        "reason": (f"the test is too insensitive to mean anything: with the identified law's model "
                                   f"uncertainty the smallest detectable deviation is {limit:.2f} m/s^2, above "
                                   f"{bound:g} m/s^2"),
                        "fit_error_mps2": None if err is None else round(err, 6),
                        "smallest_detectable_mps2": limit, "model_error_mps2": sens["model_error_mps2"],
                        "max_smallest_detectable_mps2": bound}
                    continue
            elif stated is not None and variant == "combined":
                limit, what = SPECIFIED_DEVIATION_MPS2, ("the smallest deviation its observer part is specified to "
                                                         "catch: the model's uncertainty enters only its noise-aware part")
            else:
                limit, what = _smallest_detectable(v)
            if err is None:
                continue
            if err > ratio * limit:
                v["not_evaluated"] = {
                    "code": MODEL_CODE,
                    "reason": (f"the identified law does not predict this vehicle (fit error {err:.2f} m/s^2 "
                               f"against {limit:.2f} m/s^2, {what}; ratio above {ratio:g})"),
                    "fit_error_mps2": round(err, 6), "smallest_detectable_mps2": round(limit, 6),
                    "max_fit_error_ratio": ratio}
        rule: dict[str, Any] = {"max_fit_error_ratio": ratio, "specified_deviation_mps2": SPECIFIED_DEVIATION_MPS2}
        if any(model_error(info, int(k)) is not None for k in (info.get("followers") or {})):
            rule["max_smallest_detectable_mps2"] = bound
        doc["model"] = {**info, "judgement": rule}
    for v in doc["vehicles"]:
        rec = v.get("not_evaluated")
        if v.get("monitored") and isinstance(rec, dict):
            rec["detector_flagged_s"] = rec.get("detector_flagged_s", v.get("v2x_detected_s"))
            rec["detector_isolated_s"] = rec.get("detector_isolated_s", v.get("v2i_isolated_s"))
            v.update(verdict="not_evaluated", v2x_detected_s=None, v2i_isolated_s=None)
    _resummarise(doc)
    return doc


def _resummarise(doc: dict[str, Any]) -> None:
    judged = [v for v in doc["vehicles"] if v.get("monitored") and v.get("verdict") != "not_evaluated"]
    detected = [int(v["index"]) for v in judged if v.get("v2x_detected_s") is not None]
    isolated = [int(v["index"]) for v in judged if v.get("v2i_isolated_s") is not None]
    firsts = [v["v2x_detected_s"] for v in judged if v.get("v2x_detected_s") is not None]
    v2v = not any(isinstance(w, dict) and w.get("code") == NO_V2V_CODE for w in doc.get("warnings") or [])
    verdict = decide(detected, sum(1 for v in judged if v.get("evaluated_fraction")), v2v)
    s = doc["summary"]
    s.update(attacked=verdict.attacked, verdict=str(verdict), v2x_detected=detected, v2i_isolated=isolated,
             v2v_only=[i for i in detected if i not in isolated], first_detection_s=min(firsts) if firsts else None,
             not_evaluated=[int(v["index"]) for v in doc["vehicles"]
                            if v.get("monitored") and v.get("verdict") == "not_evaluated"])
