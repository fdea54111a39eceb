"""Run directories at their edges: loading runs no code, checkpoints are durable, and a bad
checkpoint, a full disk or a resume that is refused loses and changes nothing.

Every attack goes through the CLI (`mintime.cli.main`): `mintime evaluate RUN`, `mintime
train --resume RUN`, `mintime train --mode eval --policy FILE`, `mintime learner --resume`.
A crafted file's pickle payload would create a marker file when unpickled: it never exists.
"""

from __future__ import annotations

import builtins
import errno
import hashlib
import io
import os
import pickle
import shutil
from pathlib import Path

import pytest
import torch

from mintime import files
from mintime.cli import main
from mintime.rundir import RunDir, load_state
from tests.helpers import FAST, free_port, one_line_error, read_rows, tree_digest, without_clock

TOKEN = "a-test-token-of-32-characters-ok"


class Payload:
    """What an attacker pickles: unpickling it creates `marker` (it could run anything)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (builtins.open, (str(self.marker), "w"))


def torch_bytes(obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def write_checkpoint(path: Path, data: bytes) -> None:
    """A checkpoint file with its matching hash, as `RunDir.save_checkpoint` writes them."""
    path.write_bytes(data)
    path.with_suffix(".sha256").write_text(hashlib.sha256(data).hexdigest() + "\n")


def steps_in(folder: Path, pattern: str = "step_*.pt") -> list[int]:
    return sorted(int(p.name.split("_")[1].split(".")[0]) for p in folder.glob(pattern))


def checkpoint_state(path: Path) -> dict:
    return load_state(path)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A finished sync run with two checkpoints and two snapshots (each test copies it)."""
    run = tmp_path_factory.mktemp("base") / "run"
    assert main(["train", *FAST, "--steps", "1000", "--checkpoint-every", "300",
                 "--save-every", "500", "--run-dir", str(run)]) == 0
    assert len(steps_in(run / "checkpoints")) == 2 and len(steps_in(run / "snapshots")) == 2
    return run


@pytest.fixture
def run(base_run, tmp_path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(base_run, copy)
    return copy


def newest(folder: Path) -> Path:
    return folder / f"step_{steps_in(folder)[-1]}.pt"


# -- loading runs no code -----------------------------------------------------------------------
def test_files_written_now_load_with_weights_only_and_no_allow_list(run):
    for path in [*(run / "checkpoints").glob("*.pt"), *(run / "snapshots").glob("*.pt")]:
        assert torch.serialization.get_unsafe_globals_in_checkpoint(str(path)) == [], path
        state = torch.load(path, map_location="cpu", weights_only=True)
        assert isinstance(state, dict)


@pytest.mark.parametrize("how", ["evaluate", "eval-policy"])
def test_a_pickle_payload_in_a_snapshot_is_refused_unrun(run, tmp_path, capsys, how):
    marker = tmp_path / "pwned"
    snapshot = newest(run / "snapshots")
    snapshot.write_bytes(torch_bytes({"step": 1000, "agent": "SAC", "policy": Payload(marker)}))
    before = tree_digest(run)
    if how == "evaluate":
        status = main(["evaluate", str(run), "--episodes", "2", "--episode-steps", "5"])
    else:
        out = tmp_path / "eval-run"
        status = main(["train", *FAST, "--mode", "eval", "--policy", str(snapshot),
                       "--steps", "50", "--run-dir", str(out)])
        assert not out.exists()
    assert not marker.exists(), "the snapshot's pickle ran"
    assert status == 2
    error = one_line_error(capsys)
    assert snapshot.name in error and "refused" in error, error
    assert tree_digest(run) == before


def test_a_pickle_payload_in_a_checkpoint_with_its_hash_is_refused_unrun(run, tmp_path, capsys):
    marker = tmp_path / "pwned"
    for step in steps_in(run / "checkpoints"):  # every checkpoint, each with a matching hash
        write_checkpoint(run / "checkpoints" / f"step_{step}.pt",
                         torch_bytes({"format": 1, "step": step, "counters": Payload(marker)}))
    before = tree_digest(run)
    try:
        status = main(["train", "--resume", str(run), "--steps", "2000", "--quiet"])
    finally:
        assert not marker.exists(), "the checkpoint's pickle ran"
    assert status == 2
    error = one_line_error(capsys)
    assert "no valid checkpoint" in error and "refused" in error, error
    assert tree_digest(run) == before  # config.yaml included: a refused resume changes nothing


def test_a_pickle_payload_in_a_learner_checkpoint_is_refused_unrun(tmp_path, capsys):
    learner_dir = tmp_path / "learner"
    (learner_dir / "checkpoints").mkdir(parents=True)
    from mintime.config import TrainConfig, dump_config

    (learner_dir / "config.yaml").write_text(dump_config(TrainConfig()))
    marker = tmp_path / "pwned"
    write_checkpoint(learner_dir / "checkpoints" / "step_400.pt",
                     torch_bytes({"format": 1, "step": 400, "hello": Payload(marker)}))
    try:
        status = main(["learner", "--listen", f"tcp://127.0.0.1:{free_port()}", "--token",
                       TOKEN, "--run-dir", str(learner_dir), "--resume", "--quiet"])
    finally:
        assert not marker.exists(), "the checkpoint's pickle ran"
    assert status == 2
    assert "refused" in one_line_error(capsys)


@pytest.mark.parametrize(("content", "message"), [
    (b"this is not a torch file\n", "not a torch file"),
    ("raw-pickle", "not a torch file"),  # a bare pickle, never unpickled
    (b"PK\x03\x04" + b"\x00" * 64, "not a readable torch file"),  # a broken zip archive
    ("tensor", "holds no dict"),
    ("no-policy", "lacks 'policy'"),
])
def test_evaluate_a_snapshot_that_is_not_one_exit_2_one_line(run, tmp_path, capsys, content,
                                                              message):
    marker = tmp_path / "pwned"
    if content == "raw-pickle":
        content = pickle.dumps({"policy": Payload(marker)})
    elif content == "tensor":
        content = torch_bytes(torch.zeros(3))
    elif content == "no-policy":
        content = torch_bytes({"step": 1000, "agent": "SAC"})
    newest(run / "snapshots").write_bytes(content)
    assert main(["evaluate", str(run), "--episodes", "2", "--episode-steps", "5"]) == 2
    error = one_line_error(capsys)
    assert message in error and "step_" in error, error
    assert not marker.exists()


def test_a_checkpoint_of_the_previous_format_still_resumes(run, base_run, tmp_path):
    """Format 1 pickled NumPy arrays: read with only NumPy's reconstruction allowed."""
    for step in steps_in(run / "checkpoints"):
        path = run / "checkpoints" / f"step_{step}.pt"
        state = {**checkpoint_state(path), "format": 1}  # NumPy arrays, pickled as before
        data = torch_bytes(state)
        assert "numpy.ndarray" in torch.serialization.get_unsafe_globals_in_checkpoint(
            io.BytesIO(data))
        write_checkpoint(path, data)
    assert main(["train", "--resume", str(run), "--steps", "1300", "--quiet"]) == 0
    # The same as resuming the format-2 checkpoint.
    again = tmp_path / "again"
    shutil.copytree(base_run, again)
    assert main(["train", "--resume", str(again), "--steps", "1300", "--quiet"]) == 0
    assert without_clock(read_rows(run / "episodes.csv")) == \
        without_clock(read_rows(again / "episodes.csv"))


# -- invalid checkpoints -------------------------------------------------------------------------
def test_a_checkpoint_lacking_keys_is_invalid_fallback_then_exit_2(run, capsys):
    older, latest = (run / "checkpoints" / f"step_{s}.pt" for s in steps_in(run / "checkpoints"))
    state = checkpoint_state(latest)
    del state["agent"]["critic_opt"]
    from mintime.rundir import to_plain

    write_checkpoint(latest, torch_bytes(to_plain(state)))
    assert main(["train", "--resume", str(run), "--steps", "1100", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "skipping checkpoint" in err and latest.name in err and "agent.critic_opt" in err
    # None valid: exit 2, one line, each checkpoint's reason.
    for step in steps_in(run / "checkpoints"):
        path = run / "checkpoints" / f"step_{step}.pt"
        state = checkpoint_state(path)
        del state["counters"]
        write_checkpoint(path, torch_bytes(to_plain(state)))
    assert main(["train", "--resume", str(run), "--steps", "1200", "--quiet"]) == 2
    error = one_line_error(capsys)
    assert "no valid checkpoint" in error and "lacks 'counters.step'" in error, error
    del older


def test_after_a_fallback_the_invalid_checkpoint_is_set_aside_not_kept(run, capsys):
    older, latest = steps_in(run / "checkpoints")
    path = run / "checkpoints" / f"step_{latest}.pt"
    path.write_bytes(path.read_bytes()[:1000])  # truncated: its hash no longer matches
    # The resumed run checkpoints once more before the corrupt one's step.
    assert main(["train", "--resume", str(run), "--steps", str(older + 40), "--quiet"]) == 0
    assert "skipping checkpoint" in capsys.readouterr().err
    kept = steps_in(run / "checkpoints")
    assert len(kept) == 2 and latest not in kept and older in kept, kept
    for step in kept:  # both valid
        checkpoint_state(run / "checkpoints" / f"step_{step}.pt")
    assert (run / "checkpoints" / f"step_{latest}.pt.corrupt").is_file()
    assert (run / "checkpoints" / f"step_{latest}.sha256.corrupt").is_file()


@pytest.mark.parametrize("fault", ["corrupt", "unfitting"])
def test_a_refused_resume_changes_nothing(run, capsys, fault):
    """--steps is written only once the run starts: a corrupt checkpoint, or one whose state
    does not fit the run, leaves config.yaml (and every file) byte-identical."""
    from mintime.rundir import to_plain

    for step in steps_in(run / "checkpoints"):
        path = run / "checkpoints" / f"step_{step}.pt"
        if fault == "corrupt":
            blob = bytearray(path.read_bytes())
            blob[len(blob) // 2] ^= 0xFF
            path.write_bytes(bytes(blob))
        else:  # a valid file, for another network: refused when the learner loads it
            state = checkpoint_state(path)
            state["agent"]["actor"] = {k: torch.zeros(1) for k in state["agent"]["actor"]}
            write_checkpoint(path, torch_bytes(to_plain(state)))
    before = tree_digest(run)
    status = main(["train", "--resume", str(run), "--steps", "5000", "--quiet"])
    assert tree_digest(run) == before
    assert status == 2
    assert ("no valid checkpoint" if fault == "corrupt" else "does not fit") in \
        one_line_error(capsys)


def test_learner_resume_on_a_training_run_directory_exit_2_one_line(run, capsys):
    before = tree_digest(run)
    assert main(["learner", "--listen", f"tcp://127.0.0.1:{free_port()}", "--token", TOKEN,
                 "--run-dir", str(run), "--resume", "--quiet"]) == 2
    assert "mintime train --resume" in one_line_error(capsys)
    assert tree_digest(run) == before


# -- durability and a full disk ------------------------------------------------------------------
def test_a_checkpoint_is_durable_when_save_returns(tmp_path, monkeypatch):
    """After each rename the folder is fsynced (else a power cut can lose the rename)."""
    events: list[tuple[str, object]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.fstat(fd).st_ino))
        return real_fsync(fd)

    def replace(src, dst):
        real_replace(src, dst)
        events.append(("rename", Path(dst).parent.stat().st_ino))

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    (tmp_path / "run").mkdir()
    run = RunDir(tmp_path / "run")
    run.save_checkpoint(7, {"x": torch.arange(3)})
    renames = [i for i, (kind, _) in enumerate(events) if kind == "rename"]
    assert len(renames) == 2  # the checkpoint and its hash
    for i in renames:
        folder = events[i][1]
        later = events[i + 1:]
        assert ("fsync", folder) in later, f"no fsync of the folder after rename {i}: {events}"


def test_disk_full_during_a_run_exit_2_no_tmp_and_the_checkpoints_before_intact(
        tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    real_open = builtins.open
    written = []

    class FullDisk:
        """A file on a disk that fills up halfway through the third checkpoint."""

        def __init__(self, f, name):
            self.f, self.name = f, name

        def write(self, data):
            if len(written) >= 3:
                self.f.write(data[: len(data) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self.f.write(data)

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    def full_open(path, mode="r", *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        if "w" in mode and Path(path).parent.name == "checkpoints" and \
                str(path).endswith(".pt.tmp"):
            written.append(path)
            return FullDisk(f, str(path))
        return f

    monkeypatch.setattr(files, "open", full_open, raising=False)
    assert main(["train", *FAST, "--steps", "3000", "--checkpoint-every", "300",
                 "--run-dir", str(run)]) == 2
    error = one_line_error(capsys)
    assert "No space left on device" in error and "checkpoints" in error, error
    assert not list(run.rglob("*.tmp"))
    assert steps_in(run / "checkpoints") == steps_in(run / "checkpoints", "*.sha256")
    assert len(steps_in(run / "checkpoints")) == 2
    for step in steps_in(run / "checkpoints"):  # intact, each with its hash
        assert RunDir(run).load_checkpoint() is not None
        checkpoint_state(run / "checkpoints" / f"step_{step}.pt")
    monkeypatch.undo()  # space again: the run continues from its newest checkpoint
    assert main(["train", "--resume", str(run), "--steps", "1000", "--quiet"]) == 0


def test_an_async_resume_from_a_state_that_does_not_fit_is_exit_2_one_line(tmp_path, capsys):
    """In --mode async the actor loads the checkpoint's agent itself (its weights and its
    exploration generator) before the learner process starts: a state of other shapes is one
    line, exit 2, there too (it was a RuntimeError traceback), and nothing changes."""
    from mintime.rundir import to_plain

    run = tmp_path / "async"
    assert main(["train", *FAST, "--mode", "async", "--steps", "400", "--checkpoint-every",
                 "200", "--quiet", "--run-dir", str(run)]) == 0
    for step in steps_in(run / "checkpoints"):
        path = run / "checkpoints" / f"step_{step}.pt"
        state = checkpoint_state(path)
        state["agent"]["actor"] = {k: torch.zeros(1) for k in state["agent"]["actor"]}
        write_checkpoint(path, torch_bytes(to_plain(state)))
    capsys.readouterr()
    before = tree_digest(run)
    assert main(["train", "--resume", str(run), "--steps", "600", "--quiet"]) == 2
    assert "does not fit" in one_line_error(capsys)
    assert tree_digest(run) == before
