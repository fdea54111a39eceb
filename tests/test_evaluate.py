"""`mintime evaluate`: steps to goal and steps on goal (Sec. 4)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

import mintime
from mintime.cli import main
from mintime.evaluate import EVALUATION_COLUMNS, goal_flags, goal_metrics


def test_goal_metrics_on_scripted_trajectories():
    in_goal = np.array([
        [False, False, True, True, False, True],   # first at step 3, on goal 3 steps
        [True, True, True, True, True, True],      # from the first step, all 6
        [False] * 6,                               # never
    ])
    to_goal, on_goal = goal_metrics(in_goal)
    np.testing.assert_array_equal(to_goal[:2], [3, 1])
    assert np.isnan(to_goal[2])
    np.testing.assert_array_equal(on_goal, [3, 6, 0])


class StandStill:
    """A policy that never accelerates: dot-reacher stays where it starts."""

    def act(self, obs, deterministic=False):
        assert deterministic
        return np.zeros((len(obs), 2), dtype=np.float32)


def test_batched_episodes_follow_each_env():
    # At rest, a dot-reacher episode is on goal at every step iff it starts inside the goal
    # box, and never otherwise: predictable per episode from its own reset.
    flags = goal_flags(StandStill(), "dot-reacher-easy", {"pos_tolerance": 0.5,
                       "vel_tolerance": 0.1}, episodes=40, episode_steps=7, seed=3)
    seeds = np.random.SeedSequence(3).generate_state(40)
    inside = [np.all(np.abs(mintime.make("dot-reacher-easy", formulation="contact",
                                         pos_tolerance=0.5, seed=int(s)).reset()[0][:2]) <= 0.5)
              for s in seeds]
    assert 0 < sum(inside) < 40
    to_goal, on_goal = goal_metrics(flags)
    np.testing.assert_array_equal(on_goal, np.where(inside, 7, 0))
    np.testing.assert_array_equal(np.isnan(to_goal), ~np.array(inside))


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("eval") / "run"
    assert main(["train", "--env", "dot-reacher-easy", "--time-limit", "50", "--hidden",
                 "32,32", "--steps", "1500", "--save-every", "500", "--warmup", "200",
                 "--batch-size", "32", "--threads", "1", "--quiet", "--run-dir", str(run)]) == 0
    return run


def test_evaluate_writes_evaluation_csv_and_prints_summary(trained_run, capsys):
    assert main(["evaluate", str(trained_run), "--episodes", "6", "--episode-steps", "40"]) == 0
    out = capsys.readouterr().out
    assert "steps on goal" in out and "steps to goal" in out
    assert "of 6)" in out  # how many episodes reached the goal, out of 6
    with open(trained_run / "evaluation.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == EVALUATION_COLUMNS and len(rows) == 6
    for r in rows:
        assert 0 <= int(r["steps_on_goal"]) <= 40
        assert r["steps_to_goal"] == "" or 1 <= int(r["steps_to_goal"]) <= 40
    first = sorted(int(p.stem.split("_")[1]) for p in (trained_run / "snapshots").glob("*.pt"))[0]
    assert main(["evaluate", str(trained_run), "--snapshot", str(first), "--episodes", "2",
                 "--episode-steps", "10"]) == 0
    with open(trained_run / "evaluation.csv", newline="") as f:
        assert {r["snapshot_step"] for r in csv.DictReader(f)} == {str(first)}


@pytest.mark.parametrize(("args", "message"), [
    (["--episodes", "0"], "--episodes"),
    (["--episode-steps", "x"], "--episode-steps"),
    (["--snapshot", "123"], "no snapshot at step 123"),
])
def test_evaluate_bad_input_exit_2(trained_run, capsys, args, message):
    before = (trained_run / "evaluation.csv").read_bytes() \
        if (trained_run / "evaluation.csv").exists() else None
    assert main(["evaluate", str(trained_run), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    after = (trained_run / "evaluation.csv").read_bytes() \
        if (trained_run / "evaluation.csv").exists() else None
    assert before == after


def test_evaluate_missing_run_exit_2(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nothing")]) == 2
    assert "not a run directory" in capsys.readouterr().err
