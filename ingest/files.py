"""Small helpers shared by the ingesters: regular-file checks, bounded reads, line lengths.

Evidence is read only from regular files (and, for ROS 2 bags, folders of regular files):
a FIFO would block the ingest for ever, a device (``/dev/zero``) never ends, and a symlink
out of a bag folder reads something that is not the evidence. Files are opened with
``O_NONBLOCK`` and checked with ``fstat`` on the open descriptor, so a path swapped for a
FIFO after the check cannot block either.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from forensic.errors import IngestError

#: Most entries a ROS 2 bag folder may hold (a bag has a few storage files).
MAX_FOLDER_ENTRIES = 10_000


def _kind(mode: int) -> str:
    """What a non-regular file is, for messages."""
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISDIR(mode):
        return "a folder"
    return "not a regular file"


def check_input(path: Path, folders: bool = True) -> os.stat_result:
    """Check that an input is a regular file (or a folder, when ``folders``), without opening it.

    Raises:
        IngestError: missing, unreadable, or a FIFO, device or socket (names which).
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise IngestError(f"{path}: no such file or folder") from None
    except OSError as err:
        raise IngestError(f"{path}: cannot read ({err.strerror or err})") from None
    if stat.S_ISREG(st.st_mode) or (folders and stat.S_ISDIR(st.st_mode)):
        return st
    raise IngestError(f"{path}: is {_kind(st.st_mode)}; inputs must be regular files"
                      + (" or bag folders" if folders else ""))


def open_regular(path: Path, what: str = "input") -> BinaryIO:
    """Open a regular file read-only without ever blocking (a FIFO is refused, not waited on).

    Raises:
        IngestError: missing, unreadable, or not a regular file.
    """
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise IngestError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise IngestError(f"{path}: is a folder, expected {what} file") from None
    except OSError as err:
        raise IngestError(f"{path}: cannot read ({err.strerror or err})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise IngestError(f"{path}: is {_kind(st.st_mode)}, expected {what} (a regular file)")
    return os.fdopen(fd, "rb")


def read_small_file(path: Path, max_bytes: int, what: str) -> bytes:
    """Read a whole input file that is small by nature (a drive schedule, a CSV segment).

    Args:
        path: the input, opened read-only.
        max_bytes: refuse larger files (they are not what ``what`` says).
        what: what the file should be, for messages ("a drive schedule").

    Raises:
        IngestError: missing, a folder, not a regular file, unreadable or too large.
    """
    with open_regular(path, what) as handle:
        size = os.fstat(handle.fileno()).st_size
        if size > max_bytes:
            raise IngestError(f"{path}: {size} bytes; {what} is under {max_bytes} bytes")
        try:
            data = handle.read(max_bytes + 1)
        except OSError as err:
            raise IngestError(f"{path}: cannot read ({err.strerror or err})") from None
    if len(data) > max_bytes:
        raise IngestError(f"{path}: more than {max_bytes} bytes; {what} is under {max_bytes} bytes")
    return data


def check_line_lengths(path: Path, max_line_bytes: int) -> None:
    """Refuse a text file with a line longer than ``max_line_bytes`` (before any parser sees it).

    Reads windows of ``max_line_bytes + 1`` bytes, each starting after the last line break
    of the previous one, so a file of N bytes costs about N / max_line_bytes reads and the
    memory used is one window, whatever the file.

    Raises:
        IngestError: naming the line number and byte offset where the long line starts.
    """
    with open_regular(path, "a table") as handle:
        fd = handle.fileno()
        size = os.fstat(fd).st_size
        start, lines = 0, 0  # first byte of the current line, line breaks before it
        while size - start > max_line_bytes:
            window = os.pread(fd, max_line_bytes + 1, start)
            q = window.rfind(b"\n")
            if q < 0:
                raise IngestError(
                    f"{path}: line {lines + 1} (byte offset {start}): line longer than {max_line_bytes} bytes "
                    f"(no line break within `max_line_bytes`); not a table of this format")
            lines += window.count(b"\n", 0, q + 1)
            start += q + 1


def check_lines_in(data: bytes, path: Path, max_line_bytes: int) -> None:
    """:func:`check_line_lengths` for a file already read into memory.

    Raises:
        IngestError: naming the line number and byte offset where the long line starts.
    """
    start, size = 0, len(data)
    while size - start > max_line_bytes:
        q = data.rfind(b"\n", start, start + max_line_bytes + 1)
        if q < 0:
            line = data.count(b"\n", 0, start) + 1
            raise IngestError(
                f"{path}: line {line} (byte offset {start}): line longer than "
                f"{max_line_bytes} bytes (no line break within `max_line_bytes`); not a table of "
                "this format")
        start = q + 1


def bag_folder_files(folder: Path) -> list[Path]:
    """The regular files of a bag folder, checked: no FIFO, device, socket, or link out.

    A symbolic link is followed only when it points to a regular file inside the folder;
    links to folders are refused (they can form cycles).

    Returns:
        Sorted paths of the files (as found under ``folder``).

    Raises:
        IngestError: naming the entry and what it is.
    """
    root = folder.resolve()
    found: list[Path] = []
    stack = [folder]
    entries = 0
    while stack:
        current = stack.pop()
        try:
            with os.scandir(current) as it:
                items = sorted(it, key=lambda e: e.name)
        except OSError as err:
            raise IngestError(f"{current}: cannot list the bag folder ({err.strerror or err})") from None
        for entry in items:
            entries += 1
            if entries > MAX_FOLDER_ENTRIES:
                raise IngestError(f"{folder}: more than {MAX_FOLDER_ENTRIES} entries; not a bag folder")
            p = Path(entry.path)
            if entry.is_symlink():
                try:
                    target = p.resolve(strict=True)
                    st = os.stat(target)
                except (OSError, RuntimeError):
                    raise IngestError(f"{p}: symbolic link that does not resolve (dangling or a loop)") from None
                if not target.is_relative_to(root):
                    raise IngestError(f"{p}: symbolic link to {target}, outside the bag folder; refused")
                if not stat.S_ISREG(st.st_mode):
                    raise IngestError(f"{p}: symbolic link to {_kind(st.st_mode)}; a bag folder holds regular files")
                found.append(p)
                continue
            st = entry.stat(follow_symlinks=False)
            if stat.S_ISDIR(st.st_mode):
                stack.append(p)
            elif stat.S_ISREG(st.st_mode):
                found.append(p)
            else:
                raise IngestError(f"{p}: is {_kind(st.st_mode)} inside the bag folder; a bag folder holds regular files")
    return sorted(found)


def is_number(token: str) -> bool:
    """Whether ``token`` parses as a float."""
    try:
        float(token)
    except ValueError:
        return False
    return True
