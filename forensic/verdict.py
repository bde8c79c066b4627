"""The verdict of one log: the single value the headline, the audit row, the exit code and
the terminal colour all derive from (docs/reports.md, "Verdict").

- ``attack``: a V2X detector flagged a follower and the log recorded V2V messages, so the
  platoon ran CACC and the flag is evidence of an attack;
- ``model_departure``: a detector flagged a follower but no V2V message was recorded: the
  platoon may not run CACC (human drivers, ACC), and the flag measures a departure from the
  paper's CACC model, not an attack by itself;
- ``not_evaluated``: no follower could be evaluated (a leader alone, or no valid sample);
- ``none``: followers were evaluated and nothing was flagged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Any

#: Warning code (and, in findings written before codes, location) of "no V2V message recorded".
NO_V2V_CODE = "no_v2v_recorded"
NO_V2V_LOCATION = "column v2v_u_rx_mps2"
#: Warning code of "no infrastructure mode recorded".
NO_MODE_CODE = "no_mode_ref"


class Verdict(StrEnum):
    """What one log shows (see the module docstring)."""

    ATTACK = "attack"
    MODEL_DEPARTURE = "model_departure"
    NOT_EVALUATED = "not_evaluated"
    NONE = "none"

    @property
    def attacked(self) -> bool:
        """True only for ``attack`` (the ``attacked`` field of summaries)."""
        return self is Verdict.ATTACK

    @property
    def flagged(self) -> bool:
        """A detector flagged some follower (``attack`` or ``model_departure``)."""
        return self in (Verdict.ATTACK, Verdict.MODEL_DEPARTURE)

    @property
    def colour(self) -> str:
        """The terminal colour (a rich colour name) of the headline and the audit row."""
        return _COLOURS[self]

    def exit_code(self, fail_on_findings: bool) -> int:
        """1 when ``fail_on_findings`` and the log shows an attack, else 0."""
        return 1 if fail_on_findings and self.attacked else 0


_COLOURS = {Verdict.ATTACK: "red", Verdict.MODEL_DEPARTURE: "yellow", Verdict.NOT_EVALUATED: "yellow",
            Verdict.NONE: "green"}


def decide(flagged: Sequence[int], evaluated: int, v2v_recorded: bool) -> Verdict:
    """The verdict from the flagged followers, the number of followers with at least one
    evaluated sample, and whether any V2V message was recorded."""
    if flagged:
        return Verdict.ATTACK if v2v_recorded else Verdict.MODEL_DEPARTURE
    return Verdict.NONE if evaluated > 0 else Verdict.NOT_EVALUATED


def no_v2v_warning(warnings: Sequence[object]) -> bool:
    """Whether a findings document's warnings say no V2V message was recorded (by code, or by
    the location that findings written before codes used)."""
    for w in warnings:
        if isinstance(w, Mapping) and (w.get("code") == NO_V2V_CODE or (
                "code" not in w and str(w.get("location", "")) == NO_V2V_LOCATION)):
            return True
    return False


def findings_verdict(findings: Mapping[str, Any]) -> Verdict:
    """The verdict of a findings document: its ``summary.verdict``, or, for documents written
    before that field, derived from the flags, the evaluated fractions and the warnings."""
    summary = findings.get("summary") or {}
    recorded = summary.get("verdict") if isinstance(summary, Mapping) else None
    if isinstance(recorded, str) and recorded in Verdict._value2member_map_:
        return Verdict(recorded)
    flagged = list(summary.get("v2x_detected") or []) if isinstance(summary, Mapping) else []
    vehicles = [v for v in findings.get("vehicles") or [] if isinstance(v, Mapping) and v.get("monitored")]
    evaluated = sum(1 for v in vehicles if (v.get("evaluated_fraction") is None or v["evaluated_fraction"] > 0))
    return decide(flagged, evaluated, not no_v2v_warning(findings.get("warnings") or []))
