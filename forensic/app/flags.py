"""The command line's flags for the library's settings.

Library messages name settings, never flags (tests/test_layers.py): a setting the message
starts with is :attr:`ForensicError.setting <forensic.errors.ForensicError.setting>`
(``duration_s must be > 0``), and a setting named inside a message is written in single
backticks (``no mode_ref in the trace; pass `mode` to say ...``). A command tells its own
flag for each (:func:`tell`): through :func:`forensic.cli.app.flag_errors` for its errors,
and the audit for the errors it records per log (an audit runs the ingesters and the replay
with the same settings as ``forensic ingest`` and ``forensic replay``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping

from forensic.errors import ForensicError

#: ``forensic ingest``'s resource limits (:class:`ingest.limits.Limits`, one flag each).
LIMIT_FLAGS: dict[str, str] = {
    "max_line_bytes": "--max-line-bytes", "max_chunk_bytes": "--max-chunk-bytes",
    "max_inflation": "--max-inflation", "max_decompressed_bytes": "--max-decompressed-bytes",
    "max_schema_bytes": "--max-schema-bytes", "max_schema_fields": "--max-schema-fields",
}

#: ``forensic ingest``: the ingesters' settings -> its flags (the selection settings,
#: ``vehicle``, ``platoon``, ``length`` and ``strict``, are passed down as names instead:
#: ``IngestOptions.names``).
INGEST_FLAGS: dict[str, str] = {
    "format": "--format", "topic_map": "--topic-map", "msg_dir": "--msg-dir", "mode_map": "--mode-map",
    "payload": "--payload", **LIMIT_FLAGS,
}

#: ``forensic replay`` (and the audit): the replay's settings -> its flags; a leader-only
#: trace is told to be a profile of ``forensic simulate``.
REPLAY_FLAGS: dict[str, str] = {"mode": "--mode", "simulate.profile": "`forensic simulate --profile`"}

#: ``forensic report``: the trace given instead of the one the findings name.
REPORT_FLAGS: dict[str, str] = {"trace": "--trace"}

#: The audit's errors per log: its inputs go through the ingesters and the replay, and a
#: setting an error names is told as the flag of ``forensic ingest`` or ``forensic replay``
#: (what to run on that log by hand; the audit itself takes the replay's options).
AUDIT_FLAGS: dict[str, str] = {**INGEST_FLAGS, **REPLAY_FLAGS}

#: ``forensic simulate``'s recording (:mod:`ingest.record`).
RECORD_FLAGS: dict[str, str] = {"record": "--record"}


def told(text: str, flags: Mapping[str, str]) -> str:
    """``text`` with every setting of ``flags`` it names in single backticks (not inside a
    ````literal````) told as the command's flag."""
    if "`" not in text or not flags:
        return text
    names = "|".join(re.escape(s) for s in sorted(flags, key=len, reverse=True))
    return re.sub(rf"(?<!`)`({names})`(?!`)", lambda m: flags[m.group(1)], text)


def tell(err: ForensicError, flags: Mapping[str, str]) -> ForensicError | None:
    """The error as a command tells it: the setting it is about (``err.setting``, at the start
    of the message) and the settings it names in backticks, each as the command's flag.

    Returns:
        An error of the same type (and so the same exit code) and setting, or None when the
        message names none of these settings.
    """
    text = str(err)
    out = told(text, flags)
    flag = flags.get(err.setting) if err.setting else None
    if flag is not None and err.setting is not None and f"`{err.setting}`" not in text:
        out = flag + out[len(err.setting):] if out.startswith(err.setting) else f"{flag}: {out}"
    if out == text:
        return None
    return type(err)(out, setting=err.setting)
