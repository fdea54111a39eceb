"""Whole-file reads and writes: atomic writes, CSV tables, YAML files.

Every whole-file write is atomic and durable (a temporary file, fsync, rename, fsync of the
folder), so a crash or a power cut at any moment leaves either the old file or the new one; a
write the disk refuses (full) is a `UserError` naming the file, with no temporary file left.
Reading a user's file that is missing, unreadable or malformed raises `UserError` with one line
naming it.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from mintime.errors import UserError

#: OS errors that say a path is wrong (missing, not a directory, not writable), not the disk.
USER_PATH_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `path` atomically and durably: a temporary file beside it, fsync, rename, fsync of
    the folder (the rename itself survives a power cut once this returns).

    A write the disk refuses (full, over quota, an I/O error) is a UserError naming the file;
    the temporary file is removed and `path` is as it was."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as error:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(error, USER_PATH_ERRORS):  # the caller's to report (a path the user gave)
            raise
        raise UserError(f"cannot write {path}: {error.strerror or error}") from None
    fsync_folder(path.parent)


def fsync_folder(folder: Path) -> None:
    """Flush `folder`'s entries (a rename or a new file in it) to the disk. Filesystems that
    cannot fsync a directory (some network ones) are left as they are."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as error:
        if error.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise UserError(f"cannot write {folder}: {error.strerror or error}") from None
    finally:
        os.close(fd)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def csv_cell(value: Any, digits: int | None = 6) -> str:
    """One CSV cell: None is empty; a float is rounded to `digits` decimals (None: exact)."""
    if value is None:
        return ""
    if isinstance(value, float):
        if digits is None or abs(value) >= 1e15:
            return repr(value)
        return repr(round(value, digits))
    return str(value)


def csv_line(cells: Sequence[str]) -> str:
    """One CSV line (quoted where a cell needs it), ending in a newline."""
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(cells)
    return buffer.getvalue()


def csv_text(columns: Sequence[str], rows: Iterable[dict[str, Any]],
             digits: int | None = 6) -> str:
    """A header and one line per row (missing keys are empty cells)."""
    lines = [csv_line(columns)]
    lines += [csv_line([csv_cell(row.get(c), digits) for c in columns]) for row in rows]
    return "".join(lines)


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[dict[str, Any]],
              digits: int | None = 6) -> None:
    """The whole CSV file at once, atomically."""
    atomic_write_text(path, csv_text(columns, rows, digits))


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_yaml(path: str | Path, what: str = "file") -> Any:
    """A YAML file's data; a UserError naming the file if it is missing, unreadable or not
    valid YAML (with the line of the problem where YAML knows it)."""
    import yaml

    path = Path(path)
    if not path.exists():
        raise UserError(f"{what} not found: {path}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise UserError(f"{path}: not valid YAML{where} ({error.__class__.__name__})") from None
    except (OSError, UnicodeDecodeError) as error:
        reason = getattr(error, "strerror", None) or error.__class__.__name__
        raise UserError(f"cannot read {what} {path}: {reason}") from None
