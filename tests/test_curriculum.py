"""The goal-size curriculum: parsing, values along the schedule, bad input, and the env side."""

from __future__ import annotations

import numpy as np
import pytest

import mintime
from mintime.curriculum import Curriculum, parse_curriculum
from mintime.errors import UserError


def test_parse_and_values():
    c = parse_curriculum("target_size:0.05-0.015@200000")
    assert c == Curriculum("target_size", 0.05, 0.015, 200000)
    assert c.value(0) == 0.05  # exactly the start
    assert c.value(200000) == 0.015  # exactly the end ...
    assert c.value(10**9) == 0.015  # ... and held
    assert c.value(100000) == pytest.approx(0.0325)
    assert c.value(50000) == pytest.approx(0.05 - 0.25 * 0.035)
    values = [c.value(s) for s in range(0, 200001, 1000)]
    assert all(np.diff(values) < 0)


def test_an_increasing_goal_fraction():
    c = parse_curriculum("goal_fraction:0.005-0.015@200000")
    assert (c.value(0), c.value(50000), c.value(300000)) == (0.005, pytest.approx(0.0075), 0.015)


@pytest.mark.parametrize(("text", "expected"), [
    ("target_size:0.05-0.015@2e5", Curriculum("target_size", 0.05, 0.015, 200000)),
    ("target_size:.05-1.5e-2@200_000", Curriculum("target_size", 0.05, 0.015, 200000)),
    ("  goal_fraction:1e-3-0.015@10  ", Curriculum("goal_fraction", 0.001, 0.015, 10)),
    ("goal_fraction:0.01-0.01@1", Curriculum("goal_fraction", 0.01, 0.01, 1)),
])
def test_accepted_forms(text, expected):
    assert parse_curriculum(text) == expected


def test_text_round_trips():
    for text in ("target_size:0.05-0.015@200000", "goal_fraction:0.005-0.015@7"):
        c = parse_curriculum(text)
        assert str(c) == text
        assert parse_curriculum(str(c)) == c


@pytest.mark.parametrize(("text", "message"), [
    ("", "NAME:START-END@STEPS"),
    ("target_size", "NAME:START-END@STEPS"),
    ("target_size:0.05@200000", "NAME:START-END@STEPS"),
    ("target_size:0.05-0.015", "NAME:START-END@STEPS"),
    ("target_size:a-b@100", "NAME:START-END@STEPS"),
    ("target_size:-0.05-0.015@100", "NAME:START-END@STEPS"),
    ("target_sise:0.05-0.015@100", "unknown goal parameter 'target_sise'; known: target_size"),
    ("target_size:0-0.015@100", "START must be a positive number"),
    ("target_size:0.05-0e1@100", "END must be a positive number"),
    ("target_size:0.05-0.015@0", "STEPS must be a positive integer"),
    ("target_size:0.05-0.015@1.5", "STEPS must be a positive integer"),
    ("target_size:0.05-0.015@many", "STEPS must be a positive integer"),
    (None, "curriculum must be text"),
])
def test_bad_specs_raise_one_line_user_errors(text, message):
    with pytest.raises(UserError, match=message) as error:
        parse_curriculum(text)
    assert "\n" not in str(error.value)


def test_negative_step_is_a_bug():
    with pytest.raises(ValueError, match="non-negative"):
        parse_curriculum("target_size:0.05-0.015@10").value(-1)


def test_reacher_target_size_applies_from_the_next_new_goal():
    env = mintime.make("reacher-easy", formulation="min-time", time_limit=3, seed=0)
    env.reset()
    physics = env.unwrapped.physics
    assert physics.named.model.geom_size["target", 0] == 0.05
    c = parse_curriculum("target_size:0.05-0.015@100")
    assert c.apply(env, 100) == 0.015
    assert env.unwrapped.goal_parameters() == {"target_size": 0.05}  # the current goal's
    for _ in range(3):
        *_, truncated, _ = env.step(np.zeros(2))
    assert truncated
    env.reset()  # after a timeout: the goal, its size included, is kept
    assert physics.named.model.geom_size["target", 0] == 0.05
    env.reset(seed=1)  # a new goal takes the new size
    assert physics.named.model.geom_size["target", 0] == 0.015
    assert env.unwrapped.goal_parameters() == {"target_size": 0.015}
    # dm_control's goal test follows the model's size.
    assert env.unwrapped.task.get_reward(physics) == float(
        physics.finger_to_target_dist() <= 0.015 + physics.named.model.geom_size["finger", 0])


def test_reacher_state_round_trip_keeps_the_sizes():
    env = mintime.make("reacher-easy", seed=0).unwrapped
    env.reset()
    env.set_goal_parameter("target_size", 0.03)
    env.reset()
    env.set_goal_parameter("target_size", 0.02)  # pending: not in effect yet
    state = env.get_state()
    fresh = mintime.make("reacher-easy", seed=5).unwrapped
    fresh.reset()
    fresh.set_state(state)
    assert fresh.goal_parameters() == {"target_size": 0.03}
    assert fresh.physics.named.model.geom_size["target", 0] == 0.03
    fresh.reset()
    assert fresh.goal_parameters() == {"target_size": 0.02}


def test_goal_parameter_errors():
    env = mintime.make("reacher-easy").unwrapped
    with pytest.raises(UserError,
                       match=r"no goal parameter 'goal_fraction' \(it takes: target_size\)"):
        env.set_goal_parameter("goal_fraction", 0.1)
    with pytest.raises(UserError, match="target_size must be a positive number"):
        env.set_goal_parameter("target_size", -1.0)
    ball = mintime.make("ball-in-cup").unwrapped
    with pytest.raises(UserError, match="BallInCupEnv has no goal parameter 'target_size' "
                                        r"\(it takes: none\)"):
        parse_curriculum("target_size:0.05-0.015@10").apply(ball, 0)
