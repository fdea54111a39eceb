"""Learner handles: what the actor loop holds instead of a learner.

The loop acts with `handle.act`, hands each transition to `handle.observe`, calls
`handle.after_cycle` once the cycle's action went out, and asks the handle for its part of the
checkpoint, the snapshot and the summary. Where the learner runs, and how transitions and
weights travel, is the handle's business alone:

- :class:`LocalLearner` (`--mode sync`): the `mintime.learner.Learner` itself, in-process;
  `observe` stores the transition and runs the updates that fell due.
- `mintime.loops.learner_process.LearnerProcess` (`--mode async`, `--mode remote`): a spawned
  learner process, transitions through a queue, weights back through shared memory.
- `mintime.loops.remote_learner.RemoteLearner` (`--mode remote-local`): `mintime learner`
  on a workstation, over a `RobotEndpoint`.
- :class:`PolicyOnly` (`--mode eval`): a snapshot's policy, no learner, nothing persisted.
"""

from __future__ import annotations

from typing import Any, Protocol

from mintime.learner import Learner


class LearnerLost(RuntimeError):
    """No learner for `learner_timeout` s with `--on-learner-loss stop` (exit status 3)."""


class LearnerHandle(Protocol):
    """The actor loop's view of the learner."""

    #: The policy the actor acts with (also what `--eval-every` scores).
    agent: Any
    #: Whether the run checkpoints and snapshots (not in `--mode eval`).
    persists: bool

    @property
    def updates(self) -> int:
        """Updates the learner has done (as far as the actor knows)."""

    def start(self, resume_state: dict[str, Any] | None) -> None:
        """Bring the learner up (from the run's checkpoint, when resuming)."""

    def act(self, obs: Any) -> Any:
        """The action for `obs`."""

    def observe(self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool,
                env_steps_before: int, env_steps: int, step: int) -> None:
        """Hand over one transition (the env went from `env_steps_before` to `env_steps`)."""

    def after_cycle(self, step: int) -> None:
        """Between cycles: pick up new weights; raise TrainingDiverged or LearnerLost."""

    def metrics(self) -> dict[str, float]:
        """Metric means since the last call (for a `metrics.csv` row)."""

    def state(self) -> dict[str, Any]:
        """The learner's part of the run's checkpoint."""

    def snapshot(self, env_steps: int) -> dict[str, Any]:
        """A policy snapshot's payload."""

    def finish(self) -> None:
        """The run is complete (before its summary is written)."""

    def summary(self) -> dict[str, Any]:
        """What the handle adds to `summary.json`."""

    def close(self) -> None:
        """Stop the learner (however the run ended)."""


class LocalLearner:
    """`--mode sync`: the learner in this process, updated between env steps."""

    persists = True

    def __init__(self, learner: Learner) -> None:
        self.learner = learner
        self.agent = learner.agent
        self.act = learner.agent.act

    @property
    def updates(self) -> int:
        return self.learner.updates

    def start(self, resume_state: dict[str, Any] | None) -> None:
        if resume_state is not None:
            self.learner.load_state_dict(resume_state)

    def observe(self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool,
                env_steps_before: int, env_steps: int, step: int) -> None:
        learner = self.learner
        learner.add(obs, action, reward, next_obs, terminated)
        for _ in range(learner.updates_owed(env_steps_before, env_steps)):
            learner.update(step)

    def after_cycle(self, step: int) -> None:
        del step

    def metrics(self) -> dict[str, float]:
        return self.learner.take_metrics()

    def state(self) -> dict[str, Any]:
        return self.learner.state_dict()

    def snapshot(self, env_steps: int) -> dict[str, Any]:
        return self.learner.snapshot(env_steps)

    def finish(self) -> None:
        pass

    def summary(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass


class PolicyOnly:
    """`--mode eval`: act with a snapshot's policy (deterministic); nothing learns, nothing
    is checkpointed (an interrupted evaluation starts again from step 0 on `--resume`)."""

    persists = False
    updates = 0

    def __init__(self, policy: Any, path: str) -> None:
        self.agent = policy
        self.path = path

    def start(self, resume_state: dict[str, Any] | None) -> None:
        del resume_state

    def act(self, obs: Any) -> Any:
        return self.agent.act(obs, deterministic=True)

    def observe(self, *transition: Any) -> None:
        del transition

    def after_cycle(self, step: int) -> None:
        del step

    def metrics(self) -> dict[str, float]:
        return {}

    def state(self) -> dict[str, Any]:
        return {}

    def snapshot(self, env_steps: int) -> dict[str, Any]:
        raise NotImplementedError("--mode eval writes no snapshots")  # (persists is False)

    def finish(self) -> None:
        pass

    def summary(self) -> dict[str, Any]:
        return {"policy": self.path}

    def close(self) -> None:
        pass
