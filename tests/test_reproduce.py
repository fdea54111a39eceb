"""`mintime reproduce`: each study end to end at a tiny scale (real training, real files)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mintime.cli import main
from mintime.reproduce import TIMEOUT_ENVS, Settings, eval_every, scaled
from mintime.reproduce.report import describe_goal
from mintime.reproduce.settings import hits_plan, timeouts_plan
from tests.helpers import one_line_error, read_rows


def test_scaled_budgets_and_evaluation_interval():
    assert scaled(200_000, 1.0) == 200_000
    assert scaled(200_000, 0.05) == 10_000
    assert scaled(500_000, 0.05) == 25_000
    assert scaled(20_000, 0.01) == 1000  # never below the floor
    assert eval_every(200_000) == 10_000 and eval_every(500_000) == 10_000  # Sec. 4
    assert eval_every(10_000) == 1000 and eval_every(25_000) == 1250  # ~20 points


def test_formulations_study_tiny(tmp_path):
    out = tmp_path / "report"
    args = ["reproduce", "formulations", "--scale", "0.005", "--seeds", "2", "--envs",
            "reacher-easy", "--final-episodes", "8", "--final-steps", "50", "--workers", "2",
            "--quiet", "--out", str(out)]
    assert main(args) == 0
    report = (out / "report.md").read_text()
    runs = sorted((out / "runs" / "reacher-easy" / "runs").iterdir())
    assert [r.name for r in runs] == sorted(f"formulation={f},seed={s}" for f in
                                            ("guiding", "contact", "min-time") for s in (0, 1))
    for run in runs:
        assert (run / "summary.json").is_file()
        evaluation = read_rows(run / "evaluation.csv")
        # the final policy evaluated both ways on the same 8 episodes: sampled as the paper's
        # code, and deterministic
        assert len(evaluation) == 16 and {r["snapshot_step"] for r in evaluation} != {""}
        assert sorted(r["actions"] for r in evaluation) == ["deterministic"] * 8 + [
            "sampled"] * 8
        assert {r["formulation"] for r in read_rows(run / "eval.csv")} == {
            "guiding", "contact", "min-time"}
    bars = read_rows(out / "figures" / "steps-to-goal-reacher-easy.csv")
    assert {r["group"] for r in bars} == {"guiding", "contact", "min-time"}
    # The report's table holds the figure's numbers.
    on_goal = next(r for r in bars if r["group"] == "guiding" and r["x"] == "steps_on_goal")
    assert f"{float(on_goal['mean']):,.1f}" in report
    # ... side by side with the sampled evaluation's, whose figure is drawn beside it
    sampled = read_rows(out / "figures" / "steps-to-goal-reacher-easy-sampled.csv")
    row = next(line for line in report.splitlines() if line.startswith("| reacher-easy | "
                                                                       "guiding |"))
    cells = [c.strip().split(" ")[0] for c in row.strip("|").split("|")]
    # steps on goal: sampled, then deterministic (each the mean, then its CI)
    assert cells[7] == next(f"{float(r['mean']):,.1f}" for r in sampled
                            if r["group"] == "guiding" and r["x"] == "steps_on_goal")
    assert cells[8] == f"{float(on_goal['mean']):,.1f}"
    assert "steps on goal, sampled (the paper's code) | deterministic" in report
    assert "reacher-easy, sampled actions:" in report and "reacher-easy, deterministic " \
        "actions:" in report
    for heading in ("learning", "final learned behaviour", "cross-formulation evaluation",
                    "Sizes: the paper's and mintime's"):
        assert heading in report
    assert "--scale 0.005" in report and "A reduced-scale run" in report

    # A rerun resumes: nothing is retrained or re-evaluated, the report is rewritten.
    stamps = {run.name: (run / "evaluation.csv").stat().st_mtime_ns for run in runs}
    assert main(args) == 0
    assert stamps == {run.name: (run / "evaluation.csv").stat().st_mtime_ns for run in runs}


def test_timeouts_study_tiny(tmp_path):
    """Batched (`--batched`): each time limit's seeds train as one stack."""
    out = tmp_path / "report"
    assert main(["reproduce", "timeouts", "--scale", "0.005", "--seeds", "2", "--envs",
                 "reacher-easy", "--time-limits", "5,1000", "--workers", "2", "--quiet",
                 "--batched", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    hits = read_rows(out / "hits" / "reacher-easy" / "hits.csv")
    assert {(r["time_limit"], r["seed"]) for r in hits} == {
        (t, s) for t in ("5", "1000") for s in ("0", "1")}
    runs = sorted(p.name for p in (out / "runs" / "reacher-easy" / "runs").iterdir())
    assert runs == sorted(f"time_limit={t},seed={s}" for t in (5, 1000) for s in (0, 1))
    config = (out / "runs" / "reacher-easy" / "runs" / "time_limit=5,seed=0" /
              "config.yaml").read_text()
    assert "velocity_tolerance: null" in config and "warmup: 1000" in config
    for t in (5, 1000):
        for s in (0, 1):
            stack = json.loads((out / "runs" / "reacher-easy" / "runs" / f"time_limit={t},seed={s}"
                                / "stack.json").read_text())
            assert stack["seeds"] == [0, 1]
    assert {r["stack"] for r in read_rows(out / "runs" / "reacher-easy" / "sweep.csv")} == {
        "time_limit=5,seed=0-1", "time_limit=1000,seed=0-1"}
    assert "--batched" in report
    assert "| reacher-easy | 1,000 | 5 |" in report and (out / "figures" / "hits.png").is_file()
    # the goal condition, named, and that it is the paper's released code's variant
    assert (f"Goal condition on reacher-easy: "
            f"{describe_goal('reacher-easy', {'velocity_tolerance': None})} "
            "(velocity_tolerance: null), the paper's released code's variant") in report


def test_the_diagnostic_measures_the_task_the_runs_train_on():
    """Sec. 5's hit counts (timeouts and hits studies) and the timeouts study's runs: the same
    env options (goal condition included) and reset penalty, for every task."""
    from mintime.config import TrainConfig
    from mintime.registry import split_options

    settings = Settings(study="timeouts", out=Path("unused"), seeds=3, time_limits=(5, 100))
    for env in TIMEOUT_ENVS:
        diagnostic, base, grid = timeouts_plan(settings, env)
        assert diagnostic == hits_plan(settings, env, (5, 100))  # the hits study's, too
        assert grid["time_limit"] == list(diagnostic["time_limits"])
        assert grid["seed"] == diagnostic["seeds"]
        for t in grid["time_limit"]:
            config = TrainConfig.from_dict({"env": env, **base, "time_limit": t})
            trained = split_options(env, "min-time", config.env_options())
            measured = split_options(env, "min-time", {
                "time_limit": t, "reset_penalty": diagnostic["reset_penalty"],
                **diagnostic["env_kwargs"]})
            assert trained == measured
        assert describe_goal(env, base["env_kwargs"]) == describe_goal(
            env, diagnostic["env_kwargs"])
    # the released code's variant: no velocity condition on the reacher
    assert timeouts_plan(settings, "reacher-easy")[0]["env_kwargs"] == {
        "velocity_tolerance": None}


@pytest.mark.parametrize(("args", "message"), [
    (["formulations", "--scale", "0"], "--scale"),
    (["formulations", "--seeds", "-1"], "--seeds"),
    (["formulations", "--envs", "ball-in-cup"], "--envs"),
    (["formulations", "--time-limits", "5"], "--time-limits"),
    (["hits", "--time-limits", "5,x"], "--time-limits"),
    (["hits", "--batched"], "--batched"),
    (["formulations", "--max-stack", "4"], "--max-stack is for --batched"),
    (["timeouts", "--batched", "--max-stack", "0"], "--max-stack must be a positive integer"),
    (["timeouts", "--batched", "--device", "gpu"], "--device must be cpu, cuda, cuda:N or auto"),
])
def test_bad_input_exit_2(tmp_path, capsys, args, message):
    assert main(["reproduce", *args, "--out", str(tmp_path / "r")]) == 2
    assert message in one_line_error(capsys)
    assert not (tmp_path / "r").exists()
