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

Every whole-file write is atomic and durable (a temporary file, fsync, rename, fsync of the
folder), so a crash or a power cut at any moment leaves either the old file or the new one. The
CSV logs are appended row by row; a checkpoint records how many bytes of each were written, and
resuming cuts them back to that. A full disk is one line (a `UserError`): the write that failed
leaves no temporary file, and the checkpoints before it stay as they were.

Loading runs no code: checkpoints and snapshots hold only tensors and plain data (NumPy arrays
and scalars are saved as bytes, dtype and shape) and are read with `torch.load(weights_only=True)`.
A file that holds anything else (a pickled object, which could run code when loaded) is refused
unread. Checkpoints written before this format (format 1, with pickled NumPy arrays) are read
with NumPy's array and dtype reconstruction allowed, and nothing else.

A checkpoint is valid when its hash matches and it holds the keys its reader needs; resuming
uses the newest valid one, and the newer invalid ones are set aside (`step_N.pt.corrupt`), never
counted among the kept. A resume writes nothing until its run does (`stage_config`), so a
refused resume changes nothing.

Reading a run directory (its config, its step lists) needs no torch: torch is imported where a
checkpoint or a snapshot is written or read.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import pickle
import re
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from mintime.config import TrainConfig, dump_config, load_config
from mintime.errors import UserError
from mintime.files import (  # noqa: F401 - re-exported for older imports
    atomic_write_bytes,
    atomic_write_text,
    csv_cell,
    csv_line,
    fsync_folder,
    read_csv,
    write_csv,
)
from mintime.runtime import one_line

CHECKPOINTS_KEPT = 2
#: 2: NumPy values saved as plain data; 1 (read still): NumPy arrays pickled.
CHECKPOINT_FORMAT = 2
READABLE_FORMATS = (1, 2)
#: The suffix a checkpoint found invalid is renamed with (set aside, never deleted or kept).
SET_ASIDE = ".corrupt"
_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")
_NUMPY = "__numpy__"  # the key of a NumPy value saved as plain data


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
        try:
            self._file.write(csv_line([csv_cell(row.get(c)) for c in self.columns]))
            self._file.flush()
        except OSError as error:  # a full disk: resuming cuts the log back to its checkpoint
            raise UserError(f"cannot write {self.path}: {error.strerror or error}") from None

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
        self._staged_config: TrainConfig | None = None
        self._set_aside: list[Path] = []  # invalid checkpoints, renamed at the first write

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
        self._staged_config = None
        self._commit()
        atomic_write_text(self.path / "config.yaml", dump_config(config))

    def stage_config(self, config: TrainConfig) -> None:
        """`config.yaml` becomes `config` with the run's first write (a log, a checkpoint),
        together with setting aside the invalid checkpoints: a resume refused before its run
        starts changes nothing."""
        self._staged_config = config

    def _commit(self) -> None:
        """What a resume staged, done before the run writes anything else."""
        for path in self._set_aside:
            for file in (path, path.with_suffix(".sha256")):
                if file.exists():
                    os.replace(file, file.with_name(file.name + SET_ASIDE))
        if self._set_aside:
            fsync_folder(self.checkpoints)
        self._set_aside = []
        if self._staged_config is not None:
            self.write_config(self._staged_config)

    def csv(self, name: str, columns: Sequence[str], truncate_to: int | None = None) -> CsvLog:
        self._commit()
        return CsvLog(self.path / name, columns, truncate_to)

    def write_json(self, name: str, data: dict[str, Any]) -> None:
        self._commit()
        atomic_write_text(self.path / name, json.dumps(data, indent=2) + "\n")

    # -- checkpoints -----------------------------------------------------------------------
    def checkpoint_steps(self) -> list[int]:
        return _steps_in(self.checkpoints)

    def save_checkpoint(self, step: int, state: dict[str, Any]) -> Path:
        """Write a checkpoint durably with its hash, then drop all but the newest two. When it
        returns, the checkpoint survives a crash or a power cut."""
        import torch

        self._commit()
        buffer = io.BytesIO()
        torch.save(to_plain({"format": CHECKPOINT_FORMAT, "step": step, **state}), buffer)
        data = buffer.getvalue()
        path = self.checkpoints / f"step_{step}.pt"
        self.checkpoints.mkdir(exist_ok=True)
        atomic_write_bytes(path, data)
        try:
            atomic_write_text(path.with_suffix(".sha256"),
                              hashlib.sha256(data).hexdigest() + "\n")
        except UserError:  # (a full disk) a checkpoint without its hash is no checkpoint
            path.unlink(missing_ok=True)
            raise
        for old in self.checkpoint_steps()[:-CHECKPOINTS_KEPT]:
            for suffix in (".pt", ".sha256"):
                (self.checkpoints / f"step_{old}{suffix}").unlink(missing_ok=True)
        return path

    def load_checkpoint(self, required: Iterable[str] = (), step: int | None = None
                        ) -> dict[str, Any] | None:
        """The newest valid checkpoint: its hash matches, it holds only tensors and plain data,
        and every key of `required` (dotted paths, "learner.updates") is in it.

        A newer invalid one is skipped with a warning and set aside with the run's first
        write. Returns None when there are no checkpoints at all; raises UserError (one line,
        each invalid checkpoint's reason) when there are some but none is valid. `step`: the
        checkpoint of that step and no other (a stack of seeds resumes from the checkpoints
        its members saved together).
        """
        required = tuple(required)
        steps = self.checkpoint_steps()
        if step is not None:
            if step not in steps:
                raise UserError(f"{self.checkpoints} has no checkpoint of step {step:,}")
            steps = [step]
        problems: list[tuple[Path, str, bool]] = []  # (file, reason, its contents are bad)
        for step in reversed(steps):
            path = self.checkpoints / f"step_{step}.pt"
            try:
                state = _read_checkpoint(path)
                missing = [key for key in required if not _has_key(state, key)]
                if missing:
                    raise ValueError(f"it lacks {', '.join(map(repr, missing))}")
            except OSError as error:
                problems.append((path, f"cannot read it: {error.strerror or error}", False))
                continue
            except ValueError as error:
                problems.append((path, str(error), True))
                continue
            for skipped, reason, _ in problems:
                print(f"warning: skipping checkpoint {skipped}: {reason}", file=sys.stderr)
            self._set_aside = [p for p, _, bad in problems if bad]
            return state
        if steps:
            reasons = "; ".join(f"{p.name}: {reason}" for p, reason, _ in problems)
            raise UserError(f"no valid checkpoint in {self.checkpoints} ({reasons})")
        return None

    # -- snapshots -------------------------------------------------------------------------
    def save_snapshot(self, step: int, state: dict[str, Any]) -> Path:
        import torch

        self._commit()
        buffer = io.BytesIO()
        torch.save(to_plain({"step": step, **state}), buffer)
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


def _has_key(state: Any, dotted: str) -> bool:
    for part in dotted.split("."):
        if not isinstance(state, dict) or part not in state:
            return False
        state = state[part]
    return True


def _read_checkpoint(path: Path) -> dict[str, Any]:
    data = path.read_bytes()
    hash_file = path.with_suffix(".sha256")
    if not hash_file.is_file():
        raise ValueError("its hash file is missing (interrupted while saving)")
    if hash_file.read_text().strip() != hashlib.sha256(data).hexdigest():
        raise ValueError("contents do not match its hash (corrupt or truncated)")
    # A matching hash says the file is whole, not who wrote it: it is loaded as any file is.
    state = load_state(data)
    if state.get("format") not in READABLE_FORMATS:
        raise ValueError("not a mintime checkpoint (no known format)")
    return state


# -- reading without running code --------------------------------------------------------------
def load_state(data: bytes | Path) -> dict[str, Any]:
    """The dict a checkpoint or snapshot file holds (its bytes, or its path), loaded with
    `torch.load(weights_only=True)`: tensors and plain data only, no code run. A ValueError
    with a one-line reason if it is not a torch file, holds anything else, or is no dict."""
    import torch

    if isinstance(data, Path):
        data = data.read_bytes()
    if not data.startswith(b"PK\x03\x04"):  # torch.save writes a zip archive
        raise ValueError("not a torch file")
    try:
        with _legacy_numpy_allowed(torch):
            state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise ValueError("refused: it holds objects other than tensors and plain data, which "
                         f"could run code when loaded ({_refusal(error)})") from None
    except Exception as error:  # whatever a damaged archive makes torch raise
        raise ValueError(f"not a readable torch file ({one_line(error, True)})") from None
    if not isinstance(state, dict):
        raise ValueError("it holds no dict")
    return from_plain(state)


def _refusal(error: pickle.UnpicklingError) -> str:
    """The line of torch's weights-only refusal that names what was refused."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    after = [i for i, line in enumerate(lines) if "WeightsUnpickler error" in line]
    line = lines[after[0] + 1] if after and after[0] + 1 < len(lines) else one_line(error)
    return line.split(" was not an allowed global")[0][:160]


def _legacy_numpy_allowed(torch: Any) -> Any:
    """torch.load's allow-list for the format-1 checkpoints' pickled NumPy arrays: the
    reconstruction of an array, a scalar and a dtype (under NumPy 1's and 2's module names),
    which build values from data and call nothing else."""
    import contextlib

    import numpy as np

    if not hasattr(torch.serialization, "safe_globals"):  # torch < 2.5: no legacy files
        return contextlib.nullcontext()
    core = np._core.multiarray if hasattr(np, "_core") else np.core.multiarray
    allowed = [np.ndarray, np.dtype,
               *{type(np.dtype(code)) for code in "?bBhHiIlLqQefdgFDGUS"}]  # (built by dtype)
    for name in ("_reconstruct", "scalar"):
        function = getattr(core, name)
        allowed += [(function, f"numpy._core.multiarray.{name}"),
                    (function, f"numpy.core.multiarray.{name}")]
    return torch.serialization.safe_globals(allowed)


def to_plain(value: Any, where: str = "state") -> Any:
    """`value` with each NumPy array and scalar as plain data (bytes, dtype, shape), so that
    `torch.load(weights_only=True)` reads it; containers without one are returned as they are.
    A TypeError for anything `weights_only` cannot read (it would make the file unloadable)."""
    import numpy as np
    import torch

    if isinstance(value, np.ndarray | np.generic):
        array = np.asarray(value)
        if array.dtype.hasobject or array.dtype.fields is not None:
            raise TypeError(f"{where}: a NumPy array of dtype {array.dtype} cannot be saved")
        shape = None if isinstance(value, np.generic) else tuple(array.shape)
        return {_NUMPY: (np.ascontiguousarray(array).tobytes(), array.dtype.str, shape)}
    if isinstance(value, torch.Tensor | torch.dtype | torch.device | torch.Size) or \
            type(value) in (str, bytes, int, float, bool, complex, type(None)):
        return value
    if isinstance(value, dict):
        items = {k: to_plain(v, f"{where}[{k!r}]") for k, v in value.items()}
        return _rebuilt(value, items)
    if type(value) is set:  # of plain values (its elements are hashable)
        return value
    if type(value) in (list, tuple):
        items = [to_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
        if all(a is b for a, b in zip(items, value, strict=True)):
            return value
        return type(value)(items)
    raise TypeError(f"{where}: a {type(value).__name__} cannot be saved in a run directory "
                    "(only tensors, NumPy values and plain data)")


def from_plain(value: Any) -> Any:
    """The inverse of `to_plain`: the NumPy arrays and scalars back."""
    import numpy as np

    if isinstance(value, dict):
        if len(value) == 1 and _NUMPY in value:
            data, dtype, shape = value[_NUMPY]
            array = np.frombuffer(data, dtype=np.dtype(dtype))
            return array[0] if shape is None else array.reshape(shape).copy()
        return _rebuilt(value, {k: from_plain(v) for k, v in value.items()})
    if type(value) in (list, tuple):
        items = [from_plain(v) for v in value]
        if all(a is b for a, b in zip(items, value, strict=True)):
            return value
        return type(value)(items)
    return value


def _rebuilt(original: dict, items: dict) -> dict:
    """`original` if no item changed, else a copy of it (the same type and attributes, such
    as a module state dict's `_metadata`) holding `items`."""
    if all(items[k] is original[k] for k in original):
        return original
    rebuilt = copy.copy(original)
    rebuilt.update(items)
    return rebuilt
