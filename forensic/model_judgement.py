"""Followers the model cannot judge: a "not evaluated" verdict instead of a flag
(docs/findings-format.md, "Followers not evaluated"; docs/identification.md).

A residual detector means something only where its model predicts the vehicle to within the
deviations it is meant to detect. Two cases are not judged:

- ``model_does_not_predict``: the follower's law was identified (the replay's model file
  holds an ``identification`` section), and the identified law's fit error in acceleration
  ``E`` (the RMS of the output-error fit, ``fit.residual_std.accel_mps2``) exceeds
  ``max_fit_error_ratio`` times the smallest deviation the detector is meant to detect on
  that vehicle, ``D = max(SPECIFIED_DEVIATION_MPS2, the log's noise-derived smallest
  detectable deviation)``. The noise-derived value is the noise-aware detector's lowest
  threshold (:func:`forensic.findings.smallest_detectable_mps2`), where the replay estimated
  the log's noise; without it ``D`` is the specified 0.2 m/s^2. The ratio is the model
  file's ``judgement.max_fit_error_ratio`` (default :data:`DEFAULT_MAX_FIT_ERROR_RATIO`).
- ``no_test``: the detector made no test on the follower (no ``r_c`` at all, for example
  a log shorter than the noise-aware detector's first test) and raised no flag.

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

MODEL_CODE = "model_does_not_predict"
NO_TEST_CODE = "no_test"


def max_fit_error_ratio(document: dict[str, Any], where: str) -> float:
    """The ``judgement.max_fit_error_ratio`` of a model file's document (the default when
    absent).

    Raises:
        ConfigError: not a finite number > 0 (``where`` names the file).
    """
    block = document.get("judgement")
    if block is None:
        return DEFAULT_MAX_FIT_ERROR_RATIO
    value = block.get("max_fit_error_ratio", DEFAULT_MAX_FIT_ERROR_RATIO) if isinstance(block, dict) else block
    if isinstance(value, bool) or not isinstance(value, int | float) or not (0 < value < float("inf")):
        raise ConfigError(f"{where}: judgement.max_fit_error_ratio: expected a finite number > 0, got {value!r}")
    return float(value)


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
    """Follower ``index``'s identified fit error in acceleration (m/s^2), or None."""
    rec = (model_info.get("followers") or {}).get(str(index))
    std = rec.get("residual_std") if isinstance(rec, dict) else None
    value = std.get("accel_mps2") if isinstance(std, dict) else None
    return float(value) if isinstance(value, int | float) and np.isfinite(value) else None


def judge(doc: dict[str, Any], model_info: dict[str, Any] | None) -> dict[str, Any]:
    """Mark the followers the identified model cannot judge as not evaluated (in place) and
    recompute the summary; return ``doc``."""
    info = model_info or {}
    if info.get("identified"):
        ratio = float(info.get("max_fit_error_ratio", DEFAULT_MAX_FIT_ERROR_RATIO))
        for v in doc["vehicles"]:
            if not v.get("monitored") or v.get("verdict") == "not_evaluated":
                continue
            err = fit_error(info, int(v["index"]))
            if err is None:
                continue
            limit, what = _smallest_detectable(v)
            if err > ratio * limit:
                v["not_evaluated"] = {
                    "code": MODEL_CODE,
                    "reason": (f"the identified law does not predict this vehicle (fit error {err:.2f} m/s^2 "
                               f"against {limit:.2f} m/s^2, {what}; ratio above {ratio:g})"),
                    "fit_error_mps2": round(err, 6), "smallest_detectable_mps2": round(limit, 6),
                    "max_fit_error_ratio": ratio}
        doc["model"] = {**info, "judgement": {"max_fit_error_ratio": ratio,
                                              "specified_deviation_mps2": SPECIFIED_DEVIATION_MPS2}}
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
