"""The output guard: evidence is never written to (docs/evidence-safety.md).

Every command that writes builds one :class:`OutputGuard` from the paths it reads and
checks each path it will write before writing anything:

- inputs and outputs are resolved (symbolic links followed); an output is refused when it
  *is* an input, lies *inside* an input folder (a ROS 2 bag folder counts as a whole, also
  when one of its files is named), or is a hard link of an input file (same device and
  inode, also of any file inside an input folder);
- an existing output must be a regular file (never a folder, FIFO or device), or, for a
  folder output, a folder;
- ``--force`` is not needed to replace an earlier output file of the same command; it is
  never enough to write over an input.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from forensic.errors import ConfigError

#: Files examined at most when looking for hard links inside an input folder.
MAX_LINK_SCAN = 200_000


class OutputRefused(ConfigError):
    """An output path would write over evidence (or is not a file that can be written)."""


def bag_folder(path: Path) -> Path | None:
    """The ROS 2 bag folder ``path`` belongs to (itself, or its parent holding ``metadata.yaml``)."""
    for candidate in (path, path.parent):
        if candidate.is_dir() and (candidate / "metadata.yaml").is_file():
            return candidate
    return None


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino)


def _files_below(folder: Path) -> Iterator[Path]:
    """Regular files under a folder, following no symbolic link (bounded by :data:`MAX_LINK_SCAN`)."""
    seen = 0
    stack = [folder]
    while stack and seen < MAX_LINK_SCAN:
        try:
            entries = list(os.scandir(stack.pop()))
        except OSError:
            continue
        for e in entries:
            seen += 1
            if e.is_dir(follow_symlinks=False):
                stack.append(Path(e.path))
            elif e.is_file(follow_symlinks=False):
                yield Path(e.path)


@dataclass
class OutputGuard:
    """What a command reads, resolved once; :meth:`check` refuses outputs over it.

    Attributes:
        files: resolved input files.
        folders: resolved input folders (ROS 2 bags, audited folders): nothing inside is written.
        identities: ``(st_dev, st_ino)`` of the input files.
    """

    files: set[Path] = field(default_factory=set)
    folders: set[Path] = field(default_factory=set)
    identities: set[tuple[int, int]] = field(default_factory=set)

    @classmethod
    def reading(cls, inputs: Iterable[str | os.PathLike[str] | None]) -> OutputGuard:
        """A guard for a command reading ``inputs`` (None entries and missing paths ignored)."""
        guard = cls()
        for item in inputs:
            if item is not None:
                guard.add_input(Path(item))
        return guard

    def add_input(self, path: Path) -> None:
        """Protect one more input (a file, a bag folder, or a folder read as a whole)."""
        if not os.path.lexists(path):
            return
        resolved = path.resolve()
        bag = bag_folder(resolved)
        if bag is not None:
            self.folders.add(bag)
        if resolved.is_dir():
            self.folders.add(resolved)
        else:
            self.files.add(resolved)
            ident = _identity(resolved)
            if ident is not None:
                self.identities.add(ident)
        if path.is_symlink():  # the link itself is evidence too (never replaced)
            self.files.add(Path(os.path.abspath(path)))

    def _inside_input(self, resolved: Path) -> Path | None:
        if resolved in self.files or resolved in self.folders:
            return resolved
        for folder in self.folders:
            if resolved.is_relative_to(folder):
                return folder
        return None

    def _hard_link_of_input(self, path: Path) -> bool:
        ident = _identity(path)
        if ident is None:
            return False
        if ident in self.identities:
            return True
        try:
            if os.stat(path).st_nlink < 2:
                return False
        except OSError:
            return False
        return any(_identity(f) == ident for folder in self.folders for f in _files_below(folder))

    def check(self, what: str, path: str | os.PathLike[str] | None, folder: bool = False) -> None:
        """Refuse writing ``path`` (named ``what`` in the message) over evidence.

        Args:
            what: how the message names the output (an option or a role).
            path: the output; None (an output not asked for) is accepted.
            folder: the output is a folder (else a file).

        Raises:
            OutputRefused: ``path`` is, or is inside, an input; is a hard link of an input;
                or exists and is not a regular file (a folder for ``folder``).
        """
        if path is None:
            return
        out = Path(path)
        if out.is_symlink() and Path(os.path.abspath(out)) in self.files:
            raise OutputRefused(f"{what} {out}: is an input; inputs are never written to")
        resolved = out.resolve()
        hit = self._inside_input(resolved)
        if hit is not None:
            where = "is an input" if hit == resolved else f"is inside the input {hit}"
            raise OutputRefused(f"{what} {out}: {where}; inputs are never written to")
        if os.path.lexists(out):
            try:
                mode = os.stat(out).st_mode
            except OSError:
                mode = 0
            if folder and not stat.S_ISDIR(mode):
                raise OutputRefused(f"{what} {out}: exists and is not a folder")
            if not folder and stat.S_ISDIR(mode):
                raise OutputRefused(f"{what} {out}: is a folder; give a file name")
            if not folder and mode and not stat.S_ISREG(mode):
                raise OutputRefused(f"{what} {out}: is not a regular file (a device, FIFO or socket)")
            if not folder and self._hard_link_of_input(out):
                raise OutputRefused(f"{what} {out}: is a hard link of an input; inputs are never written to")
        for parent in resolved.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise OutputRefused(f"{what} {out}: {parent} is not a folder")
                break

    def check_all(self, outputs: Iterable[tuple[str, str | os.PathLike[str] | None]]) -> None:
        """:meth:`check` each ``(what, path)`` file output.

        Raises:
            OutputRefused: see :meth:`check`.
        """
        for what, path in outputs:
            self.check(what, path)


def refuse_irregular_inputs(paths: Iterable[str | os.PathLike[str] | None]) -> None:
    """Refuse an input that is a FIFO, a device or a socket before anything opens it (opening
    a FIFO blocks for ever; a device never ends).

    Raises:
        OutputRefused: an input exists and is neither a regular file nor a folder.
    """
    for item in paths:
        if item is None or not os.path.lexists(item):
            continue
        try:
            mode = os.stat(item).st_mode
        except OSError:
            continue  # a broken link: the reader names it
        if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
            raise OutputRefused(f"{item}: not a regular file (a FIFO, device or socket); never read")


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 text through a temporary file beside ``path``, then rename it into place
    (a reader never sees half a file; an interrupted write leaves no partial output)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
