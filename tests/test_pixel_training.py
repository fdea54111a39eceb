"""Training from pixels end to end: PixelSAC and the frame buffer in the training loop, exact
resume, the goal-size curriculum, and evaluation of pixel policies (tiny images)."""

from __future__ import annotations

import pytest

from mintime.cli import main
from tests.helpers import one_line_error, read_rows, without_clock

TINY = ["--env", "visual-reacher-easy", "--env-kwargs", "image_size:40,40", "--time-limit",
        "40", "--hidden", "16,16", "--warmup", "60", "--batch-size", "8", "--buffer-size",
        "2000", "--threads", "1", "--quiet", "--log-every", "50", "--save-every", "150",
        "--checkpoint-every", "150"]


def test_pixel_run_resumes_exactly(tmp_path):
    assert main(["train", *TINY, "--steps", "300", "--run-dir", str(tmp_path / "long")]) == 0
    assert main(["train", *TINY, "--steps", "150", "--run-dir", str(tmp_path / "short")]) == 0
    assert main(["train", "--resume", str(tmp_path / "short"), "--steps", "300",
                 "--quiet"]) == 0
    long = read_rows(tmp_path / "long" / "metrics.csv")
    assert len(long) == 6 and float(long[-1]["updates"]) > 0
    assert without_clock(read_rows(tmp_path / "short" / "metrics.csv")) == \
        without_clock(long)
    assert without_clock(read_rows(tmp_path / "short" / "episodes.csv")) == \
        without_clock(read_rows(tmp_path / "long" / "episodes.csv"))


def test_curriculum_moves_the_goal_size_and_is_logged(tmp_path):
    run = tmp_path / "run"
    assert main(["train", *TINY, "--steps", "300", "--curriculum",
                 "target_size:0.08-0.02@200", "--run-dir", str(run)]) == 0
    values = [float(r["goal_parameter"]) for r in read_rows(run / "metrics.csv")]
    # Applied at each reset: the value of the step of the last reset before each log row.
    assert values == sorted(values, reverse=True) and values[0] <= 0.08
    assert values[-1] == pytest.approx(0.02)


def test_curriculum_for_a_parameter_the_env_lacks_is_refused(tmp_path, capsys):
    assert main(["train", *TINY, "--steps", "100", "--curriculum",
                 "goal_fraction:0.1-0.2@100", "--run-dir", str(tmp_path / "r")]) == 2
    assert "goal_fraction" in one_line_error(capsys)
    assert not (tmp_path / "r").exists()


def test_pixel_policies_evaluate_and_score_across_formulations(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", *TINY, "--steps", "150", "--eval-every", "150", "--eval-episodes",
                 "2", "--run-dir", str(run)]) == 0
    assert {r["formulation"] for r in read_rows(run / "eval.csv")} == {"guiding", "contact",
                                                                   "min-time"}
    assert main(["evaluate", str(run), "--episodes", "3", "--episode-steps", "20",
                 "--threads", "1"]) == 0
    assert len(read_rows(run / "evaluation.csv")) == 3
    assert "steps on goal" in capsys.readouterr().out


def test_an_image_too_small_for_the_encoder_is_refused_before_writing(tmp_path, capsys):
    args = [a if a != "image_size:40,40" else "image_size:24,24" for a in TINY]
    assert main(["train", *args, "--steps", "100", "--run-dir", str(tmp_path / "r")]) == 2
    assert "too small" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_sim_visual_reacher_feeds_the_previous_action_to_the_networks(tmp_path):
    import mintime
    from mintime.evaluate import load_policy

    env = mintime.make("sim-visual-reacher", image_size=(40, 40), seed=0)
    obs, _ = env.reset()
    assert (obs["prev_action"] == 0).all()
    action = env.action_space.sample()
    obs, *_ = env.step(action)
    assert obs["prev_action"] == pytest.approx(action)
    state = env.get_state()
    env.step(env.action_space.sample())
    env.set_state(state)
    assert env.unwrapped._prev_action == pytest.approx(action)  # restored with the state

    run = tmp_path / "run"
    assert main(["train", "--env", "sim-visual-reacher", "--env-kwargs", "image_size:40,40",
                 "--time-limit", "30", "--hidden", "16,16", "--warmup", "40", "--batch-size",
                 "8", "--buffer-size", "500", "--threads", "1", "--quiet", "--steps", "80",
                 "--run-dir", str(run)]) == 0
    policy = load_policy(next((run / "snapshots").glob("*.pt")))
    assert policy.config.previous_action
    assert policy.state_dim == policy.encoder.feature_dim + 6 + 3  # proprio 6, action 3
