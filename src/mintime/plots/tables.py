"""The CSV tables the figures read (`episodes.csv`, `eval.csv`, `evaluation.csv`, `hits.csv`):
a table checked for its columns and a numeric cell checked for its value, as `UserError`s that
name the file and line."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

from mintime.errors import UserError


def read_table(path: Path, columns: Sequence[str]) -> list[dict[str, str]]:
    """The rows of a CSV file that must have `columns` (UserError if missing or unreadable)."""
    if not path.is_file():
        raise UserError(f"{path} not found")
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            missing = [c for c in columns if c not in header]
            if missing:
                raise UserError(f"{path}: no column {', '.join(missing)} (a corrupt or foreign "
                                f"file?)")
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise UserError(f"{path}: unreadable ({error})") from None
    for line, row in enumerate(rows, start=2):
        if None in row or any(row[c] is None for c in columns):
            raise UserError(f"{path}, line {line}: wrong number of fields (a corrupt file?)")
    return rows


def number(path: Path, line: int, column: str, text: str) -> float:
    """A numeric cell; NaN for an empty one (no value), UserError for anything else."""
    text = text.strip()
    if not text:
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"{path}, line {line}: {column} {text!r} is not a number") from None
    if math.isinf(value):
        raise UserError(f"{path}, line {line}: {column} is {text}")
    return value
