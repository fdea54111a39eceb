"""`mintime.cli.main`: what the user can fix ends in one line (exit 2), a diverged run in one
line (exit 1), and anything else is a bug that shows its traceback."""

from __future__ import annotations

import errno
import os
import subprocess
import sys

import pytest

import mintime.cli
from mintime.cli import main
from mintime.errors import TrainingDiverged, UserError
from mintime.remote.wire import TransportError


def stderr_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def failing_envs(monkeypatch, error: BaseException) -> None:
    """`mintime envs` raises `error` (every command goes through the same `main`)."""

    def handler(args):
        raise error

    monkeypatch.setattr(mintime.cli, "_envs_command", handler)


def test_user_error_is_not_a_value_error():
    assert not issubclass(UserError, ValueError)
    with pytest.raises(UserError):
        raise UserError("bad flag")


def test_a_user_error_is_one_line_and_exit_2(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--steps", "0", "--run-dir", str(run)]) == 2
    assert stderr_lines(capsys) == ["mintime train: error: steps must be positive, got 0"]
    assert not run.exists()


@pytest.mark.parametrize("error", [ValueError("operands could not be broadcast together"),
                                   IndexError("index 3 is out of bounds"),
                                   RuntimeError("mat1 and mat2 shapes cannot be multiplied")])
def test_a_bug_propagates_instead_of_exit_2(monkeypatch, error):
    failing_envs(monkeypatch, error)
    with pytest.raises(type(error), match=str(error)):
        main(["envs"])


def test_a_bug_deep_in_training_propagates(monkeypatch, tmp_path):
    import mintime.training

    def broken(config):
        raise ValueError("shape mismatch deep in SAC")

    monkeypatch.setattr(mintime.training, "check_task", broken)
    with pytest.raises(ValueError, match="shape mismatch"):
        main(["train", "--env", "dot-reacher-easy", "--run-dir", str(tmp_path / "r")])


def test_a_bug_shows_its_traceback_and_exit_1():
    code = ("import sys, mintime.cli as cli\n"
            "def broken(args):\n"
            "    return [][0]\n"
            "cli._envs_command = broken\n"
            "sys.exit(cli.main(['envs']))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1
    assert "Traceback" in done.stderr and "IndexError" in done.stderr


def test_training_diverged_in_any_command_is_one_line_and_exit_1(monkeypatch, capsys):
    failing_envs(monkeypatch, TrainingDiverged("non-finite critic loss at step 1200\n(detail)"))
    assert main(["envs"]) == 1
    assert stderr_lines(capsys) == ["mintime envs: non-finite critic loss at step 1200"]


def test_a_transport_error_in_any_command_is_one_line_and_exit_2(monkeypatch, capsys):
    failing_envs(monkeypatch, TransportError("the learner did not answer"))
    assert main(["envs"]) == 2
    assert stderr_lines(capsys) == ["mintime envs: error: the learner did not answer"]


@pytest.mark.parametrize("error", [
    FileNotFoundError(errno.ENOENT, "No such file or directory", "/data/missing.csv"),
    PermissionError(errno.EACCES, "Permission denied", "/data/locked"),
    IsADirectoryError(errno.EISDIR, "Is a directory", "/data"),
])
def test_an_os_error_on_a_path_is_one_line_and_exit_2(monkeypatch, capsys, error):
    failing_envs(monkeypatch, error)
    assert main(["envs"]) == 2
    assert stderr_lines(capsys) == [f"mintime envs: error: {error.filename}: {error.strerror}"]


@pytest.mark.parametrize("error", [PermissionError("operation not permitted"),
                                   OSError(errno.ENOSPC, "No space left on device")])
def test_other_os_errors_propagate(monkeypatch, error):
    failing_envs(monkeypatch, error)
    with pytest.raises(OSError):
        main(["envs"])


def test_config_on_a_directory_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["train", "--config", str(tmp_path), "--run-dir", str(tmp_path / "r")]) == 2
    lines = stderr_lines(capsys)
    assert len(lines) == 1 and "cannot read config file" in lines[0] and "directory" in lines[0]
    assert not (tmp_path / "r").exists()


def test_config_not_utf8_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"steps: 10\nenv: \xff\xfe\x80\n")
    assert main(["train", "--config", str(bad), "--run-dir", str(tmp_path / "r")]) == 2
    lines = stderr_lines(capsys)
    assert len(lines) == 1 and "cannot read config file" in lines[0] and str(bad) in lines[0]


def test_main_sets_headless_mujoco_unless_the_caller_chose(monkeypatch, capsys):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    assert main(["envs"]) == 0
    assert os.environ["MUJOCO_GL"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert main(["envs"]) == 0
    assert os.environ["MUJOCO_GL"] == "osmesa"
    capsys.readouterr()


def test_train_sets_torch_threads_where_the_command_starts(monkeypatch, tmp_path):
    import mintime.training

    calls = []
    monkeypatch.setattr(mintime.cli, "configure_torch", lambda threads: calls.append(threads))
    monkeypatch.setattr(mintime.training, "train", lambda config, run_dir, **kw: 0)
    assert main(["train", "--env", "dot-reacher-easy", "--threads", "3",
                 "--run-dir", str(tmp_path / "r")]) == 0
    assert calls == [3]


def argument_error(capsys, argv: list[str]) -> list[str]:
    """What `main(argv)` wrote to stderr for a command line argparse refuses (exit 2)."""
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err.strip().splitlines()


@pytest.mark.parametrize("argv, command, message", [
    (["train", "--lr"], "train", "argument --lr: expected one argument"),
    (["train", "--stpes", "10"], "train", "unrecognized arguments: --stpes 10"),
    (["evaluate"], "evaluate", "the following arguments are required: run_dir"),
    (["evaluate", "run", "--formulation", "x"], "evaluate", "argument --formulation: invalid"),
    (["reproduce", "timeouts"], "reproduce", "the following arguments are required: --out"),
    (["bogus"], "", "argument COMMAND: invalid choice: 'bogus'"),
])
def test_an_argument_error_is_one_line_and_where_to_look(capsys, argv, command, message):
    """Not the whole usage text (7 to 23 lines): the error, then the --help to read."""
    prog = " ".join(["mintime", command]).strip()
    error, hint = argument_error(capsys, argv)
    assert error.startswith(f"{prog}: error: {message}"), error
    assert hint == f"see `{prog} --help`"


def test_every_command_reports_an_unknown_flag_and_a_missing_argument_in_two_lines(capsys):
    _, commands = mintime.cli.parsers()
    assert {"envs", "train", "hits", "evaluate", "plot", "sweep", "reproduce", "learner",
            "env-server"} <= set(commands)
    required = []
    for name, parser in commands.items():
        hint = f"see `mintime {name} --help`"
        lines = argument_error(capsys, [name, "--no-such-flag"])
        assert lines[0].startswith(f"mintime {name}: error: ") and lines[1:] == [hint], lines
        try:  # parsing only: a command with no required argument would run
            parser.parse_args([])
        except SystemExit as done:
            assert done.code == 2
            lines = capsys.readouterr().err.strip().splitlines()
            assert lines == [f"mintime {name}: error: {lines[0].split(': error: ')[1]}", hint]
            assert "required" in lines[0]
            required.append(name)
    assert {"evaluate", "plot", "sweep", "reproduce", "learner", "env-server"} <= set(required)
