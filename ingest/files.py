"""Small helpers shared by the ingesters: bounded whole-file reads and token checks."""

from __future__ import annotations

from pathlib import Path

from forensic.errors import IngestError


def read_small_file(path: Path, max_bytes: int, what: str) -> bytes:
    """Read a whole input file that is small by nature (a drive schedule, a CSV segment).

    Args:
        path: the input, opened read-only.
        max_bytes: refuse larger files (they are not what ``what`` says).
        what: what the file should be, for messages ("a drive schedule").

    Raises:
        IngestError: missing, a folder, unreadable or too large.
    """
    try:
        size = path.stat().st_size
        if size > max_bytes:
            raise IngestError(f"{path}: {size} bytes; {what} is under {max_bytes} bytes")
        with open(path, "rb") as handle:
            return handle.read()
    except FileNotFoundError:
        raise IngestError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise IngestError(f"{path}: is a folder, expected {what} file") from None
    except OSError as err:
        raise IngestError(f"{path}: cannot read ({err.strerror or err})") from None


def is_number(token: str) -> bool:
    """Whether ``token`` parses as a float."""
    try:
        float(token)
    except ValueError:
        return False
    return True
