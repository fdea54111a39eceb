"""`mintime train --mode remote-local`: the robot's computer acts, a workstation learns.

    mintime train --env ENV --mode remote-local --remote tcp://HOST:5555 --token SECRET ...

The actor loop is the one of every mode; its learner handle is :class:`RemoteLearner`: each
cycle hands its transition to a `RobotEndpoint` (it never blocks) and picks up newer policy
weights when they came. The run directory here is a normal run directory (episodes, timing,
snapshots of the policy in use, checkpoints); the learner's is on the workstation
(`mintime learner --run-dir`, `mintime.loops.learner_server`).

- The robot side's checkpoint keeps its stream id, `transitions_sent` and every transition the
  learner has not yet persisted, so a resumed robot side resends them and nothing is lost.
- At the end it says it is done and waits (up to `FLUSH_TIMEOUT` s) until the learner has
  checkpointed everything; `summary.json` then has `transitions_sent` (equal to the learner's
  `learner.json` `transitions_received`) and `transitions_persisted`.
- While no learner is reachable the robot keeps acting with the last policy; with
  `--on-learner-loss stop` it checkpoints and stops (exit status 3) after `LEARNER_TIMEOUT`.
- A learner whose history cannot be this stream's (restarted without `--resume`) raises
  `TransportError`: one line on stderr, exit status 2.
"""

from __future__ import annotations

import sys
from typing import Any

from mintime.config import TrainConfig
from mintime.learner import make_agent, resolve_device, seeds, snapshot_payload
from mintime.loops.handles import LearnerLost
from mintime.remote.endpoints import RobotEndpoint, TransitionBatch
from mintime.remote.payloads import load_policy_arrays, robot_hello, transition_arrays
from mintime.remote.wire import MessageError

#: Seconds the robot side waits at the end for the learner to persist everything.
FLUSH_TIMEOUT = 60.0
#: Seconds without any message from the learner before it counts as lost.
LEARNER_TIMEOUT = 5.0


class RemoteLearner:
    """The robot side's handle on `mintime learner` over the transport."""

    persists = True

    def __init__(self, config: TrainConfig, observation_space: Any, action_space: Any,
                 token: str | None) -> None:
        self.config = config
        self.token = token  # the shared secret (never written to the run)
        self.spaces = (observation_space, action_space)
        # The learner's initial weights (same seed) until it publishes newer ones.
        self.agent = make_agent(config, observation_space, action_space,
                                seeds(config.seed)["agent"], resolve_device(config.device))
        self.act = self.agent.act
        self.updates = 0  # the policy version in use (= the learner's updates at publication)
        self.endpoint: RobotEndpoint | None = None
        self.flushed = False

    def start(self, resume_state: dict[str, Any] | None) -> None:
        resumed: dict[str, Any] = {}
        if resume_state is not None:
            self.agent.load_state_dict(resume_state["agent"])  # the policy in use, its noise
            self.updates = resume_state["counters"]["updates"]
            transport = resume_state["transport"]
            unpersisted = transport["unpersisted"]
            resumed = {"stream": transport["stream"], "first_seq": transport["sent"],
                       "unpersisted": None if unpersisted is None else TransitionBatch(
                           unpersisted["first_seq"], unpersisted["arrays"])}
        self.endpoint = RobotEndpoint.connect(
            self.config.remote, self.token, learner_timeout=LEARNER_TIMEOUT,
            hello=robot_hello(self.config, *self.spaces), **resumed)

    def close(self) -> None:
        if self.endpoint is not None:
            self.endpoint.close()

    # -- the two ends of the link ------------------------------------------------------------
    def observe(self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool,
                env_steps_before: int, env_steps: int, step: int) -> None:
        self.endpoint.send(transition_arrays(obs, action, reward, next_obs, terminated))

    def after_cycle(self, step: int) -> None:
        policy = self.endpoint.poll(0)
        if policy is not None:
            try:
                load_policy_arrays(self.agent, policy.arrays)
                self.updates = policy.version
            except MessageError as error:  # a learner with another network: keep ours
                print(f"warning: ignored policy version {policy.version}: {error}",
                      file=sys.stderr)
        if self.config.on_learner_loss == "stop" and self.endpoint.learner_lost():
            raise LearnerLost(f"no learner at {self.config.remote} for {LEARNER_TIMEOUT:g} s")

    def metrics(self) -> dict[str, float]:
        return {}  # (the learner's metrics are in its own run directory)

    # -- what is persisted -------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        batch = self.endpoint.unpersisted_transitions()
        return {"agent": self.agent.state_dict(), "transport": {
            "stream": self.endpoint.stream, "sent": self.endpoint.transitions_sent,
            "unpersisted": None if batch is None else {"first_seq": batch.first_seq,
                                                       "arrays": batch.arrays}}}

    def snapshot(self, env_steps: int) -> dict[str, Any]:
        return snapshot_payload(self.agent, env_steps, self.config)

    def finish(self) -> None:
        """Tell the learner the run is over and wait until it has persisted everything."""
        self.endpoint.finish()
        self.flushed = self.endpoint.flush(FLUSH_TIMEOUT, persisted=True)
        self.endpoint.finish()  # once more, in case the learner was down at the first
        if not self.flushed:
            print(f"warning: the learner at {self.config.remote} has persisted "
                  f"{self.endpoint.transitions_persisted:,} of "
                  f"{self.endpoint.transitions_sent:,} transitions; the rest are in this run's "
                  f"last checkpoint", file=sys.stderr)

    def summary(self) -> dict[str, Any]:
        e = self.endpoint
        return {"remote": self.config.remote, "transitions_sent": e.transitions_sent,
                "transitions_acknowledged": e.transitions_acknowledged,
                "transitions_persisted": e.transitions_persisted,
                "retransmitted": e.retransmitted, "policy_version": self.updates}
