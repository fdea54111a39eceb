"""What a figure writes: the figure (`.png`, `.pdf`, `.svg`) and its numbers, `FILE.csv` next
to it (columns `CSV_COLUMNS`), both checked before anything is read (`check_out`) and written
together at the end, each to a temporary file first (fsync), then both renamed."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mintime import files
from mintime.errors import UserError
from mintime.figures import figure_bytes

CSV_COLUMNS = ("group", "x", "n", "mean", "ci_low", "ci_high")
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def check_out(out: str | Path) -> Path:
    """Refuse an --out that cannot be written, before reading anything."""
    out = Path(out)
    if out.suffix.lower() not in FIGURE_SUFFIXES:
        raise UserError(f"--out {out}: the figure's name must end in "
                        f"{', '.join(FIGURE_SUFFIXES)} (its numbers go next to it, .csv)")
    for path in (out, out.with_suffix(".csv")):
        if path.is_dir():
            raise UserError(f"cannot write to --out {out}: {path} is a directory")
    from mintime.rundir import check_writable

    check_writable(out, out.parent)
    return out


def csv_row(group: str, x: Any, n: int, mean: float, low: float,
            high: float) -> dict[str, Any]:
    """One row of the plot CSV; a NaN mean or bound becomes None (an empty cell)."""
    def value(v: float) -> float | None:
        return None if math.isnan(v) else float(v)

    return {"group": group, "x": x, "n": int(n), "mean": value(mean), "ci_low": value(low),
            "ci_high": value(high)}


def csv_text(rows: Sequence[dict]) -> str:
    """`rows` as the plot CSV (`CSV_COLUMNS`; a None bound is an empty cell, floats exact)."""
    return files.csv_text(CSV_COLUMNS, rows, digits=None)


def render(fig: Any, out: Path) -> bytes:
    """The figure's bytes in the format `out`'s suffix names."""
    return figure_bytes(fig, out.suffix.lower().lstrip("."))


def write_outputs(out_png: Path, fig: Any, rows: Sequence[dict],
                  inputs: Sequence[Path]) -> None:
    """Render `fig` and write it and FILE.csv: both to temporary files first, then both
    renamed. UserError if an output is one of the `inputs` or cannot be written."""
    figure = render(fig, out_png)
    out_csv = out_png.with_suffix(".csv")
    read = {p.resolve() for p in inputs}
    for path in (out_png, out_csv):
        if path.resolve() in read:
            raise UserError(f"--out {out_png} would overwrite the input {path}")
    written = [(out_png, figure), (out_csv, csv_text(rows).encode())]
    temporary = [path.with_name(path.name + ".tmp") for path, _ in written]
    try:
        out_png.parent.mkdir(parents=True, exist_ok=True)
        for tmp, (_, data) in zip(temporary, written, strict=True):
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for tmp, (path, _) in zip(temporary, written, strict=True):
            os.replace(tmp, path)
    except OSError as error:
        for tmp in temporary:
            tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write --out {out_png}: {error.strerror or error}") from None
