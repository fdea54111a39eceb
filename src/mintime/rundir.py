"""The run directory: the only place a run writes anything.

```
runs/NAME/
  config.yaml            the full resolved TrainConfig (repeat with --config)
  episodes.csv           one row per task episode
  metrics.csv            losses, temperature, entropy, Q values, throughput every --log-every
  tb/                    TensorBoard events (the same scalars)
  checkpoints/step_N.pt  full training state, for --resume (the last two are kept),
  checkpoints/step_N.sha256   ...each valid only with its matching hash
  snapshots/step_N.pt    the policy and critics every --save-every steps, for evaluation
  learning_curve.png     written at the end
  summary.json           written when the run is done
```

Every whole-file write is atomic (a temporary file, fsync, then rename), so a crash at any
moment leaves either the old file or the new one. The CSV logs are appended row by row; a
checkpoint records how many bytes of each were written, and resuming cuts them back to that.

Reading a run directory (its config, its step lists) needs no torch: torch is imported where a
checkpoint or a snapshot is written or read.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mintime.config import TrainConfig, dump_config, load_config
from mintime.errors import UserError
from mintime.files import (  # noqa: F401 - re-exported for older imports
    atomic_write_bytes,
    atomic_write_text,
    csv_cell,
    csv_line,
    read_csv,
    write_csv,
)

CHECKPOINTS_KEPT = 2
CHECKPOINT_FORMAT = 1
_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")


class CsvLog:
    """An append-only CSV file whose length can be recorded and rolled back to."""

    def __init__(self, path: Path, columns: Sequence[str], truncate_to: int | None = None):
        self.path = path
        self.columns = list(columns)
        header = csv_line(self.columns).encode()
        if truncate_to is None or not path.exists():
            atomic_write_bytes(path, header)
        else:
            with open(path, "rb") as f:
                if f.read(len(header)) != header:
                    raise UserError(f"{path}: its header is not {','.join(self.columns)}")
            with open(path, "r+b") as f:
                f.truncate(max(truncate_to, len(header)))
        self._file = open(path, "a", newline="")  # noqa: SIM115 - closed by close()

    def write(self, row: dict[str, Any]) -> None:
        self._file.write(csv_line([csv_cell(row.get(c)) for c in self.columns]))
        self._file.flush()

    def offset(self) -> int:
        """Bytes written so far (what a checkpoint records)."""
        self._file.flush()
        return self._file.tell()

    def close(self) -> None:
        self._file.close()


def check_writable(out: Path, folder: Path) -> None:
    """Refuse a flag's output `out` (to be written in `folder`, made if missing) that cannot be
    written: the nearest existing ancestor of `folder` must be a writable directory."""
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"cannot write to --out {out}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UserError(f"cannot write to --out {out}: {probe} is not writable")


class RunDir:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.checkpoints = self.path / "checkpoints"
        self.snapshots = self.path / "snapshots"

    # -- creating and opening --------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, config: TrainConfig) -> RunDir:
        run = cls(path)
        if run.path.exists() and (not run.path.is_dir() or any(run.path.iterdir())):
            raise UserError(
                f"run directory {run.path} already exists; continue it with "
                f"--resume {run.path} or choose another --run-dir"
            )
        try:
            run.checkpoints.mkdir(parents=True, exist_ok=True)
            run.snapshots.mkdir(exist_ok=True)
            run.write_config(config)
        except OSError as error:
            raise UserError(f"cannot create run directory {run.path}: {error.strerror}") from None
        return run

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        run = cls(path)
        if not (run.path / "config.yaml").is_file():
            raise UserError(f"{run.path} is not a run directory (no config.yaml)")
        return run  # opening writes nothing: analysis reads run directories

    def config(self) -> TrainConfig:
        return load_config(self.path / "config.yaml")

    def write_config(self, config: TrainConfig) -> None:
        atomic_write_text(self.path / "config.yaml", dump_config(config))

    def csv(self, name: str, columns: Sequence[str], truncate_to: int | None = None) -> CsvLog:
        return CsvLog(self.path / name, columns, truncate_to)

    def write_json(self, name: str, data: dict[str, Any]) -> None:
        atomic_write_text(self.path / name, json.dumps(data, indent=2) + "\n")

    # -- checkpoints -----------------------------------------------------------------------
    def checkpoint_steps(self) -> list[int]:
        return _steps_in(self.checkpoints)

    def save_checkpoint(self, step: int, state: dict[str, Any]) -> Path:
        """Write a checkpoint atomically with its hash, then drop all but the newest two."""
        import torch

        buffer = io.BytesIO()
        torch.save({"format": CHECKPOINT_FORMAT, "step": step, **state}, buffer)
        data = buffer.getvalue()
        path = self.checkpoints / f"step_{step}.pt"
        self.checkpoints.mkdir(exist_ok=True)
        atomic_write_bytes(path, data)
        atomic_write_text(path.with_suffix(".sha256"), hashlib.sha256(data).hexdigest() + "\n")
        for old in self.checkpoint_steps()[:-CHECKPOINTS_KEPT]:
            for suffix in (".pt", ".sha256"):
                (self.checkpoints / f"step_{old}{suffix}").unlink(missing_ok=True)
        return path

    def load_checkpoint(self) -> dict[str, Any] | None:
        """The newest valid checkpoint; a corrupt one is skipped with a warning.

        Returns None when there are no checkpoints at all; raises UserError when there are
        some but none is valid.
        """
        steps = self.checkpoint_steps()
        for step in reversed(steps):
            path = self.checkpoints / f"step_{step}.pt"
            try:
                return _read_checkpoint(path)
            except (OSError, ValueError, RuntimeError, EOFError) as error:
                print(f"warning: skipping checkpoint {path}: {error}", file=sys.stderr)
        if steps:
            raise UserError(f"no valid checkpoint in {self.checkpoints}")
        return None

    # -- snapshots -------------------------------------------------------------------------
    def save_snapshot(self, step: int, state: dict[str, Any]) -> Path:
        import torch

        buffer = io.BytesIO()
        torch.save({"step": step, **state}, buffer)
        path = self.snapshots / f"step_{step}.pt"
        self.snapshots.mkdir(exist_ok=True)
        atomic_write_bytes(path, buffer.getvalue())
        return path

    def snapshot_steps(self) -> list[int]:
        return _steps_in(self.snapshots)


def _steps_in(folder: Path) -> list[int]:
    if not folder.is_dir():
        return []
    steps = [int(m.group(1)) for p in folder.iterdir() if (m := _STEP_FILE.match(p.name))]
    return sorted(steps)


def _read_checkpoint(path: Path) -> dict[str, Any]:
    import torch

    data = path.read_bytes()
    hash_file = path.with_suffix(".sha256")
    if not hash_file.is_file():
        raise ValueError("its hash file is missing (interrupted while saving)")
    if hash_file.read_text().strip() != hashlib.sha256(data).hexdigest():
        raise ValueError("contents do not match its hash (corrupt or truncated)")
    # Our own file, verified by its hash: full unpickling is safe here (never for a peer).
    state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError("not a mintime checkpoint")
    return state
