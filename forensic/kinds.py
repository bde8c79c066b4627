"""Closed vocabularies of the configuration, as ``StrEnum`` (each member equals its string).

The observer bank takes plain strings (``BankConfig(variant="paper")``); these enums are
what the application layer and the CLI parse options into, so an unknown value is refused
once, at the edge, with the list of known values.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TypeVar

from forensic.errors import ConfigError


class Variant(StrEnum):
    """Scheme variants of the observer bank (``forensic.observer.VARIANTS`` describes each)."""

    PAPER = "paper"
    PAPER_TRUTH = "paper-truth"
    MEASURED_INPUTS = "measured-inputs"
    RECOVERED_CONTROL = "recovered-control"
    CONTROL_RESIDUAL = "control-residual"
    COMBINED = "combined"


class ObserverKind(StrEnum):
    """The two observers of a follower: the V2X detector and the V2I isolator."""

    DETECTOR = "detector"
    ISOLATOR = "isolator"


class LossPolicy(StrEnum):
    """What a vehicle does while V2V messages are lost (``BankConfig.v2v_loss``)."""

    HOLD = "hold"
    DROP = "drop"
    EITHER = "either"


class IsolatorStart(StrEnum):
    """The isolator's state at the V2X flag (``BankConfig.isolator_start``)."""

    DETECTOR = "detector"
    MEASURED = "measured"


E = TypeVar("E", bound=StrEnum)


def parse(enum: type[E], value: str, what: str, plural: str | None = None) -> E:
    """``value`` as a member of ``enum`` (``what``/``plural`` name it in the message).

    Raises:
        ConfigError: not a member (names ``what`` and the known values).
    """
    try:
        return enum(value)
    except ValueError:
        known = ", ".join(m.value for m in enum)
        raise ConfigError(f"{what} {value!r}: known {plural or what + 's'}: {known}") from None
