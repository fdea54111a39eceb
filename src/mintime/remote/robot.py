"""`mintime train --mode remote-local`: the robot's computer acts, a workstation learns.

    mintime train --env ENV --mode remote-local --remote tcp://HOST:5555 --token SECRET ...

The control loop is the real-time loop (`RealtimeTrainer`); each cycle hands its transition
to a `RobotEndpoint` (it never blocks) and picks up newer policy weights when they came. The
run directory here is a normal run directory (episodes, timing, snapshots of the policy in
use, checkpoints); the learner's is on the workstation (`mintime learner --run-dir`).

- The robot side's checkpoint keeps its stream id, `transitions_sent` and every transition the
  learner has not yet persisted, so a resumed robot side resends them and nothing is lost.
- At the end it says it is done and waits (up to `FLUSH_TIMEOUT` s) until the learner has
  checkpointed everything; `summary.json` then has `transitions_sent` (equal to the learner's
  `learner.json` `transitions_received`) and `transitions_persisted`.
- While no learner is reachable the robot keeps acting with the last policy; with
  `--on-learner-loss stop` it checkpoints and stops (exit status 3) after `learner_timeout`.
- A learner whose history cannot be this stream's (restarted without `--resume`) raises
  `TransportError`: one line on stderr, exit status 2.
"""

from __future__ import annotations

import sys
from typing import Any

from mintime.async_loop import RealtimeTrainer
from mintime.config import TrainConfig
from mintime.remote.endpoints import RobotEndpoint, TransitionBatch
from mintime.remote.learner import robot_hello
from mintime.remote.payloads import load_policy_arrays, transition_arrays
from mintime.remote.wire import MessageError

#: Seconds the robot side waits at the end for the learner to persist everything.
FLUSH_TIMEOUT = 60.0
#: Seconds without any message from the learner before it counts as lost.
LEARNER_TIMEOUT = 5.0
#: Exit status of a run stopped by `--on-learner-loss stop`.
LEARNER_LOST_STATUS = 3


class LearnerLost(RuntimeError):
    """No learner for `LEARNER_TIMEOUT` s with `--on-learner-loss stop`."""


class RemoteLocalTrainer(RealtimeTrainer):
    keeps_buffer = False  # the learner's buffer is on the workstation

    def __init__(self, config: TrainConfig, run: Any, quiet: bool = False,
                 token: str | None = None) -> None:
        super().__init__(config, run, quiet, token)
        self.endpoint: RobotEndpoint | None = None
        self.flushed = False

    def train(self, resume_state: dict[str, Any] | None = None, resuming: bool = False) -> int:
        resumed: dict[str, Any] = {}
        transport = (resume_state or {}).get("transport")
        if transport is not None:
            unpersisted = transport["unpersisted"]
            resumed = {"stream": transport["stream"], "first_seq": transport["sent"],
                       "unpersisted": None if unpersisted is None else TransitionBatch(
                           unpersisted["first_seq"], unpersisted["arrays"])}
        self.endpoint = RobotEndpoint.connect(
            self.config.remote, self.token, learner_timeout=LEARNER_TIMEOUT,
            hello=robot_hello(self.config, self.env.observation_space, self.env.action_space),
            **resumed)
        try:
            return super().train(resume_state, resuming)
        except LearnerLost as lost:
            self._checkpoint()
            self._close_logs()
            print(f"mintime train: {lost}; stopped at step {self.counters.step:,} "
                  f"(--on-learner-loss stop); checkpoint saved, continue with: mintime train "
                  f"--resume {self.run.path} --token ...", file=sys.stderr)
            return LEARNER_LOST_STATUS
        finally:
            self.endpoint.close()

    # -- the two ends of the link ------------------------------------------------------------
    def _store(self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool,
               env_steps_before: int) -> None:
        del env_steps_before
        self.endpoint.send(transition_arrays(obs, action, reward, next_obs, terminated))

    def _between_cycles(self) -> None:
        policy = self.endpoint.poll(0)
        if policy is not None:
            try:
                load_policy_arrays(self.agent, policy.arrays)
                self.counters.updates = policy.version
            except MessageError as error:  # a learner with another network: keep ours
                print(f"warning: ignored policy version {policy.version}: {error}",
                      file=sys.stderr)
        if self.config.on_learner_loss == "stop" and self.endpoint.learner_lost():
            raise LearnerLost(f"no learner at {self.config.remote} for {LEARNER_TIMEOUT:g} s")

    def _update(self) -> None:
        raise AssertionError("remote-local mode updates on the learner")

    # -- state -------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        state = super()._state()
        batch = self.endpoint.unpersisted_transitions()
        state["transport"] = {
            "stream": self.endpoint.stream, "sent": self.endpoint.transitions_sent,
            "unpersisted": None if batch is None else {"first_seq": batch.first_seq,
                                                       "arrays": batch.arrays}}
        return state

    def summary(self) -> dict[str, Any]:
        # Tell the learner the run is over and wait until it has persisted everything.
        self.endpoint.finish()
        self.flushed = self.endpoint.flush(FLUSH_TIMEOUT, persisted=True)
        self.endpoint.finish()  # once more, in case the learner was down at the first
        if not self.flushed:
            print(f"warning: the learner at {self.config.remote} has persisted "
                  f"{self.endpoint.transitions_persisted:,} of "
                  f"{self.endpoint.transitions_sent:,} transitions; the rest are in this run's "
                  f"last checkpoint", file=sys.stderr)
        out = super().summary()
        out["remote"] = self.config.remote
        out["transitions_sent"] = self.endpoint.transitions_sent
        out["transitions_acknowledged"] = self.endpoint.transitions_acknowledged
        out["transitions_persisted"] = self.endpoint.transitions_persisted
        out["retransmitted"] = self.endpoint.retransmitted
        out["policy_version"] = self.counters.updates
        return out
