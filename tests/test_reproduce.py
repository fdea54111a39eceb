"""`mintime reproduce`: each study end to end at a tiny scale (real training, real files)."""

from __future__ import annotations

import pytest

from mintime.cli import main
from mintime.reproduce import eval_every, scaled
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
        assert len(evaluation) == 8 and {r["snapshot_step"] for r in evaluation} != {""}
        assert {r["formulation"] for r in read_rows(run / "eval.csv")} == {
            "guiding", "contact", "min-time"}
    bars = read_rows(out / "figures" / "steps-to-goal-reacher-easy.csv")
    assert {r["group"] for r in bars} == {"guiding", "contact", "min-time"}
    # The report's table holds the figure's numbers.
    on_goal = next(r for r in bars if r["group"] == "guiding" and r["x"] == "steps_on_goal")
    assert f"{float(on_goal['mean']):,.1f}" in report
    for heading in ("learning", "final learned behaviour", "cross-formulation evaluation",
                    "Sizes: the paper's and mintime's"):
        assert heading in report
    assert "--scale 0.005" in report and "A reduced-scale run" in report

    # A rerun resumes: nothing is retrained or re-evaluated, the report is rewritten.
    stamps = {run.name: (run / "evaluation.csv").stat().st_mtime_ns for run in runs}
    assert main(args) == 0
    assert stamps == {run.name: (run / "evaluation.csv").stat().st_mtime_ns for run in runs}


def test_timeouts_study_tiny(tmp_path):
    out = tmp_path / "report"
    assert main(["reproduce", "timeouts", "--scale", "0.005", "--seeds", "2", "--envs",
                 "reacher-easy", "--time-limits", "5,1000", "--workers", "2", "--quiet",
                 "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    hits = read_rows(out / "hits" / "reacher-easy" / "hits.csv")
    assert {(r["time_limit"], r["seed"]) for r in hits} == {
        (t, s) for t in ("5", "1000") for s in ("0", "1")}
    runs = sorted(p.name for p in (out / "runs" / "reacher-easy" / "runs").iterdir())
    assert runs == sorted(f"time_limit={t},seed={s}" for t in (5, 1000) for s in (0, 1))
    config = (out / "runs" / "reacher-easy" / "runs" / "time_limit=5,seed=0" /
              "config.yaml").read_text()
    assert "velocity_tolerance: null" in config and "warmup: 1000" in config
    assert "| reacher-easy | 1,000 | 5 |" in report and (out / "figures" / "hits.png").is_file()


@pytest.mark.parametrize(("args", "message"), [
    (["formulations", "--scale", "0"], "--scale"),
    (["formulations", "--seeds", "-1"], "--seeds"),
    (["formulations", "--envs", "ball-in-cup"], "--envs"),
    (["formulations", "--time-limits", "5"], "--time-limits"),
    (["hits", "--time-limits", "5,x"], "--time-limits"),
])
def test_bad_input_exit_2(tmp_path, capsys, args, message):
    assert main(["reproduce", *args, "--out", str(tmp_path / "r")]) == 2
    assert message in one_line_error(capsys)
    assert not (tmp_path / "r").exists()
