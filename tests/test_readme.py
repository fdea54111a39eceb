"""The README's quick start is what CI runs."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command_verbatim():
    command = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert "pytest" in command
    assert "lint-imports" in command  # the layers contract of pyproject.toml
    readme_lines = (ROOT / "README.md").read_text().splitlines()
    assert command in readme_lines


def test_readme_main_job_is_a_mintime_train_run():
    readme = (ROOT / "README.md").read_text()
    quick_start = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = [line for line in quick_start.splitlines() if line.startswith("python3 -m venv")]
    assert len(commands) == 2
    assert "mintime train" in commands[0] and "pytest" in commands[1]
