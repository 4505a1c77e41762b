"""Check a command's arguments before its work starts: output paths (a bad path costs seconds, not a
run) and seeds.

``cspr`` subcommands call :func:`output_folder` for ``--out FOLDER`` and :func:`output_file` for
``--json FILE`` / ``--plot FILE`` right after parsing; each raises :class:`OutputPathError` (a
``ValueError``, so ``cspr`` exits with code 2 and one line) naming the option and the path:

- a folder is needed where a file (or ``/dev/null``, or any non-folder) exists;
- a file is needed where a folder exists;
- the path lies under a file (``results.txt/out``);
- the nearest existing folder cannot be written (permissions, a read-only file system): checked by
  creating and removing a temporary file there, which also holds for root, whom ``os.access``
  always allows.

Nothing is created: missing folders are made by the command when it writes. A file output may be
an existing writable file (overwritten) or a character device such as ``/dev/null`` (discarded).
"""

from __future__ import annotations

import argparse
import stat
import tempfile
from pathlib import Path


class OutputPathError(ValueError):
    """An output path that the command could not write to."""


def _nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists."""
    current = path
    while not current.exists() and current != current.parent:
        current = current.parent
    return current


def _check_writable_folder(option: str, path: Path, folder: Path) -> None:
    """OutputPathError unless ``folder`` (an existing folder) accepts a new file."""
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".cspr-write-check-"):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise OutputPathError(f"{option} {str(path)!r}: cannot write in the folder {str(folder)!r} ({reason})") from exc


def _check_ancestors(option: str, path: Path) -> None:
    """OutputPathError if the nearest existing ancestor of ``path`` is not a writable folder."""
    ancestor = _nearest_existing(path.parent if path.parent != path else path)
    if not ancestor.is_dir():
        raise OutputPathError(f"{option} {str(path)!r}: lies under {str(ancestor)!r}, which is a file, not a folder")
    _check_writable_folder(option, path, ancestor)


def output_folder(path: str | Path, option: str = "--out") -> Path:
    """``path`` as a folder the command can create or write into; OutputPathError otherwise.

    Parameters
    ----------
    path
        The folder the command will write its files into (created if missing).
    option
        The command-line option, for the message (e.g. ``"--out"``).
    """
    folder = Path(path)
    if folder.exists():
        if not folder.is_dir():
            raise OutputPathError(f"{option} {str(folder)!r}: exists and is not a folder; expected a folder")
        _check_writable_folder(option, folder, folder)
        return folder
    _check_ancestors(option, folder)
    return folder


def output_file(path: str | Path, option: str = "--json") -> Path:
    """``path`` as a file the command can create or overwrite; OutputPathError otherwise.

    Parameters
    ----------
    path
        The file the command will write (its missing folders are created).
    option
        The command-line option, for the message (e.g. ``"--json"``).
    """
    file = Path(path)
    if file.exists():
        mode = file.stat().st_mode
        if stat.S_ISDIR(mode):
            raise OutputPathError(f"{option} {str(file)!r}: is a folder; expected a file name")
        if stat.S_ISCHR(mode):  # /dev/null and the like: writing discards
            return file
        try:
            with file.open("ab"):
                pass
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            raise OutputPathError(f"{option} {str(file)!r}: cannot be written ({reason})") from exc
        return file
    _check_ancestors(option, file)
    return file


def seed_argument(text: str) -> int:
    """``type=`` of a ``--seed`` option: a non-negative integer (what NumPy's seeding accepts)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer seed, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer seed, got {value}")
    return value
