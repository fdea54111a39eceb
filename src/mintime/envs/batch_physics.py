"""What the batched MuJoCo engine (`mintime.envs.batched`) needs from a MuJoCo GoalEnv: the
`BatchPhysics` its public `batch_physics()` returns. A leaf of `mintime.envs`: the envs that
give one import it, and the engine reads it, so neither imports the other."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

#: MuJoCo data fields by name, arrays with any leading axes (none: one state; (lanes,) or
#: (lanes, steps): a batch of states).
Fields = Mapping[str, np.ndarray]


class ResetStream(Protocol):
    """The resets of one seeded env, in order."""

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        """The next reset: (the physics state, `BatchPhysics.state_spec`; the goal it drew)."""
        ...


@dataclass(frozen=True)
class BatchPhysics:
    """What the engine needs from a MuJoCo GoalEnv, from its public `batch_physics()`."""

    model: Any  # mujoco.MjModel, set up by a first reset (e.g. the reacher's target size)
    substeps: int  # mj_step calls per env step
    state_spec: int  # the mjtState of the reset states (the full integration state)
    fields: tuple[str, ...]  # the MjData fields `observe` and `goal_test` read
    goal_fields: tuple[str, ...]  # those `goal_test` reads
    observe: Callable[[Fields], np.ndarray]  # the env's observation, over arrays
    goal_test: Callable[[Fields], tuple[np.ndarray, np.ndarray]]  # (reached, distance)
    goal_model_field: str | None  # the model field the goal lives in (None: no such field)
    goal_index: tuple[Any, ...]  # where in that field
    reset_stream: Callable[[int], ResetStream]  # the resets of the env built with a seed
