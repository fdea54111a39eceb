"""A goal-size curriculum (Sec. 6, "Using a curriculum to train a robust policy").

The paper trains its UR5 and Franka reachers with "the acceptable threshold for reaching a goal
state ... progressively reduced over time" over 200K steps. Here a curriculum moves one *goal
parameter* of the env linearly from an easy value at step 0 to its final value at `steps`, and
holds it there:

    target_size:0.05-0.015@200000    reacher target radius 0.05 -> 0.015 over 200K steps
    goal_fraction:0.005-0.015@200000 mask goal: colour fraction 0.5% -> 1.5% over 200K steps

The text is ``NAME:START-END@STEPS``; START and END are positive numbers (``1e-3`` is fine),
STEPS a positive integer (``200000``, ``2e5``, ``200_000``). Bad text raises
`mintime.errors.UserError` with one line that says what is wrong.

Envs take goal parameters through ``env.set_goal_parameter(name, value)`` (see
`mintime.envs.base.GoalEnv`); a value set there applies from the next reset that draws a new
goal (a goal-keeping reset keeps the goal, its size included). `Curriculum.apply(env, step)` is
the one call a training loop needs; calling it every step is cheap.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from mintime.errors import UserError
from mintime.values import parse_integer

#: The goal parameters envs take, and what they mean.
GOAL_PARAMETERS: dict[str, str] = {
    "target_size": "radius of the target (reacher: dm_control's target_size; "
                   "sim-visual-reacher: the red disc's radius, in metres)",
    "goal_fraction": "share of the image the target colour must cover (mask goals)",
}

_EXAMPLE = "target_size:0.05-0.015@200000"
_NUMBER = r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_SPEC = re.compile(rf"^(?P<name>[^:]*):(?P<start>{_NUMBER})-(?P<end>{_NUMBER})@(?P<steps>.*)$")


@dataclass(frozen=True)
class Curriculum:
    """`name` moves linearly from `start` (step 0) to `end` (step `steps`), then stays at `end`."""

    name: str
    start: float
    end: float
    steps: int

    def value(self, step: int) -> float:
        """The parameter's value at `step` (the loop's step counter, >= 0). Exactly `start` at
        step 0 and exactly `end` from `steps` on."""
        if step < 0:
            raise ValueError(f"step must be non-negative, got {step}")
        if step >= self.steps:
            return self.end
        f = step / self.steps
        return (1.0 - f) * self.start + f * self.end

    def apply(self, env: Any, step: int) -> float:
        """Set the parameter's value at `step` on `env` (a GoalEnv or any wrapper of one) and
        return it. The env uses it from its next new goal."""
        value = self.value(step)
        env.unwrapped.set_goal_parameter(self.name, value)
        return value

    def __str__(self) -> str:
        """The spec text: `parse_curriculum(str(c)) == c`."""
        return f"{self.name}:{self.start!r}-{self.end!r}@{self.steps}"


def parse_curriculum(text: str) -> Curriculum:
    """``NAME:START-END@STEPS`` as a Curriculum, or a UserError naming what is wrong."""
    if not isinstance(text, str):
        raise UserError(f"curriculum must be text like {_EXAMPLE}, got {text!r}")
    match = _SPEC.match(text.strip())
    if match is None:
        raise UserError(f"curriculum {text!r} must look like NAME:START-END@STEPS with "
                        f"positive numbers, e.g. {_EXAMPLE}")
    name = match["name"].strip()
    if name not in GOAL_PARAMETERS:
        raise UserError(f"curriculum {text!r}: unknown goal parameter {name!r}; "
                        f"known: {', '.join(GOAL_PARAMETERS)}")
    start, end = float(match["start"]), float(match["end"])
    for label, value in (("START", start), ("END", end)):
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"curriculum {text!r}: {label} must be a positive number, "
                            f"got {value!r}")
    steps = parse_integer(f"curriculum {text!r}: STEPS", match["steps"].replace("_", ""), 1)
    return Curriculum(name, start, end, steps)
