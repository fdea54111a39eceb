"""`--mode async` / `--mode remote`: the learner in its own (spawned) process.

Acme's actor / learner split: the learner process owns the replay buffer and the SAC updates
(one `mintime.learner.Learner`). The actor and the learner meet only through

- one `multiprocessing` queue, actor -> learner: transitions, and in the same stream the
  requests for the learner's state (so a state reply covers exactly the transitions sent
  before the request), and a reply queue back;
- shared memory, learner -> actor: the acting network's parameters as one flat tensor under a
  seqlock (:class:`SharedPolicy`), and a small statistics tensor (updates, metric sums, a
  divergence flag). The actor reads the version between cycles and copies the weights only
  when it changed; it never waits for the learner.

Async runs are not bit-reproducible (how many updates happen between two cycles depends on
the machine).
"""

from __future__ import annotations

import contextlib
import os
import queue
import time
from typing import Any

import numpy as np
import torch

from mintime.config import TrainConfig
from mintime.errors import TrainingDiverged
from mintime.learner import (
    METRIC_KEYS,
    Learner,
    divergence,
    make_agent,
    resolve_device,
    seeds,
    snapshot_payload,
    state_fits,
)

#: Seconds the actor waits for the learner's state at a checkpoint before declaring it dead.
STATE_TIMEOUT = 300.0
#: The learner process runs this much nicer than the actor (a lower scheduling priority).
LEARNER_NICENESS = 10
#: The statistics tensor the learner shares: [updates, diverged, metric count, metric sums...,
#: seconds spent updating, transitions received, seconds from this session's first update to
#: its latest].
_UPDATES, _DIVERGED, _COUNT, _SUMS = 0, 1, 2, 3
_BUSY = _SUMS + len(METRIC_KEYS)
_RECEIVED = _BUSY + 1
_ACTIVE = _RECEIVED + 1
_STATS_SIZE = _ACTIVE + 1


class SharedPolicy:
    """A flat copy of some parameters in shared memory under a seqlock.

    The writer makes the version odd, copies, makes it even; a reader copies only when the
    version is even and changed since its last copy, and keeps the copy only if the version
    did not move while it read (else it tries again after the next cycle).
    """

    def __init__(self, params: list[torch.Tensor]) -> None:
        numel = sum(p.numel() for p in params)
        self.flat = torch.zeros(numel, dtype=torch.float32).share_memory_()
        self.version = torch.zeros(1, dtype=torch.int64).share_memory_()

    def publish(self, params: list[torch.Tensor]) -> None:
        self.version += 1  # odd: being written
        with torch.no_grad():
            flat = torch.cat([p.detach().reshape(-1) for p in params])
            self.flat.copy_(flat)  # (from the learner's device, if it is not the CPU)
        self.version += 1

    def read_into(self, params: list[torch.Tensor], seen: int) -> int:
        """Copy into `params` if there is a new complete version; returns the version held."""
        version = int(self.version)
        if version == seen or version % 2:
            return seen
        staged = self.flat.clone()  # a torn read must never reach the acting parameters
        if int(self.version) != version:
            return seen
        with torch.no_grad():
            offset = 0
            for p in params:
                n = p.numel()
                p.copy_(staged[offset:offset + n].view_as(p))
                offset += n
        return version


def acting_params(agent: Any) -> list[torch.Tensor]:
    """What acting reads: the actor's parameters (and a pixel agent's encoder's)."""
    from mintime.remote.payloads import acting_modules

    return [p.data for m in acting_modules(agent).values() for p in m.parameters()]


def learner_threads(config: TrainConfig) -> int:
    return config.learner_threads or max(1, (os.cpu_count() or 2) - 1)


def learner_main(config_dict: dict[str, Any], spaces: dict[str, Any], init: dict[str, Any] | None,
                 transitions: Any, replies: Any, policy: SharedPolicy, stats: torch.Tensor,
                 parent: int) -> None:
    """The learner process: the Learner's updates under its cap, publishing the acting
    weights after each update. This process's own settings are set here, where it starts."""
    from mintime.runtime import configure_torch, ignore_stop_signals

    ignore_stop_signals()  # the terminal's Ctrl-C reaches the whole group: the actor decides
    # Background work: when the cores are contended the actor's cycle wins, not an update.
    with contextlib.suppress(OSError):
        os.nice(LEARNER_NICENESS)
    config = TrainConfig.from_dict(config_dict)
    configure_torch(learner_threads(config))
    learner = Learner(config, spaces["observation_space"], spaces["action_space"],
                      resolve_device(config.device))
    if init is not None:
        learner.load_state_dict(init)
        policy.publish(acting_params(learner.agent))
    params = acting_params(learner.agent)
    stats[_UPDATES] = learner.updates
    stats[_RECEIVED] = learner.received
    replies.put({"ready": True})
    diverged = False
    first_update: float | None = None
    while True:
        if os.getppid() != parent:  # the actor is gone (killed): no one reads these updates
            return
        allowed = learner.updates if diverged else learner.updates_allowed()
        try:  # wait for data only when no update is allowed
            message = (transitions.get(timeout=0.1) if learner.updates >= allowed
                       else transitions.get_nowait())
        except queue.Empty:
            message = None
        if message is not None:
            kind = message[0]
            if kind == "t":
                learner.add(*message[1:])
                stats[_RECEIVED] = learner.received
            elif kind == "state":
                # put() pickles later, in a feeder thread, while updates go on: copy now.
                replies.put(learner.state_dict(copy=True))
            elif kind == "stop":
                replies.put({"updates": learner.updates, "received": learner.received})
                return
            continue
        if learner.updates < allowed:
            start = time.perf_counter()
            if first_update is None:
                first_update = start
            try:
                values = learner.update(step=learner.received)
            except TrainingDiverged:
                diverged = True  # the actor reports it, with its step, and stops
                stats[_DIVERGED] = 1
            else:
                policy.publish(params)
                stats[_SUMS:_BUSY] += values.double().cpu()
                stats[_COUNT] += 1
            stats[_UPDATES] = learner.updates
            now = time.perf_counter()
            stats[_BUSY] += now - start
            stats[_ACTIVE] = now - first_update


class LearnerProcess:
    """The actor's handle on a learner process: acts with a local copy of the acting
    network, kept up to date from shared memory."""

    persists = True

    def __init__(self, config: TrainConfig, observation_space: Any, action_space: Any,
                 checkpoints: Any) -> None:
        self.config = config
        self.spaces = {"observation_space": observation_space, "action_space": action_space}
        self.checkpoints = checkpoints
        # The same initial weights as the learner's agent (same seed), until it publishes.
        self.agent = make_agent(config, observation_space, action_space,
                                seeds(config.seed)["agent"], resolve_device(config.device))
        self.act = self.agent.act
        self._params = acting_params(self.agent)
        self._policy = SharedPolicy(self._params)
        self._stats = torch.zeros(_STATS_SIZE, dtype=torch.float64).share_memory_()
        self._version = 0
        self._policy_reads = 0  # new weights picked up (the summary's policy_reads)
        self._seen = (0.0, torch.zeros(len(METRIC_KEYS), dtype=torch.float64))
        self._first_updates = 0
        self._cycles = 0
        self._process: Any = None

    @property
    def updates(self) -> int:
        return int(self._stats[_UPDATES])

    # -- the learner process -----------------------------------------------------------------
    def start(self, resume_state: dict[str, Any] | None) -> None:
        import torch.multiprocessing as mp

        init = None
        if resume_state is not None:
            init = {k: resume_state[k] for k in ("agent", "buffer", "learner")}
            if "torch_rng" in resume_state:
                init["torch_rng"] = resume_state["torch_rng"]
            # The learner's weights; the actor's exploration noise is its own generator's.
            with state_fits("actor"):
                self.agent.load_state_dict({**resume_state["agent"],
                                            "act_gen": resume_state["actor_act_gen"]})
            self._first_updates = resume_state["learner"]["updates"]
        context = mp.get_context("spawn")
        self._transitions, self._replies = context.Queue(), context.Queue()
        self._process = context.Process(
            target=learner_main, name="mintime-learner", daemon=True,
            args=(self.config.to_dict(), self.spaces, init, self._transitions, self._replies,
                  self._policy, self._stats, os.getpid()))
        self._process.start()
        self._reply("did not start")  # start-up (imports, a resumed buffer) is no cycle
        self._busy0 = float(self._stats[_BUSY])

    def _reply(self, failure: str) -> dict[str, Any]:
        deadline = time.monotonic() + STATE_TIMEOUT
        while True:
            try:
                return self._replies.get(timeout=1.0)
            except queue.Empty:
                if not self._process.is_alive() or time.monotonic() > deadline:
                    raise RuntimeError(f"the learner process {failure}") from None

    def close(self) -> None:
        if self._process is None:
            return
        if self._process.is_alive():
            self._transitions.put(("stop",))
            with contextlib.suppress(queue.Empty):
                self._replies.get(timeout=30)
            self._process.join(timeout=10)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join()
        self._process = None

    # -- the two ends of the pipe ------------------------------------------------------------
    def observe(self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool,
                env_steps_before: int, env_steps: int, step: int) -> None:
        # put() hands the message to a feeder thread: the control loop never blocks here.
        # (pickled later by the feeder thread: copies, in case the env reuses its arrays)
        self._transitions.put(("t", _copy(obs), np.array(action), float(reward),
                               _copy(next_obs), bool(terminated)))

    def after_cycle(self, step: int) -> None:
        self._cycles += 1
        version = self._policy.read_into(self._params, self._version)
        if version != self._version:
            self._policy_reads += 1
            self._version = version
        if self._stats[_DIVERGED] > 0:
            raise divergence("loss in the learner", step, self.updates, self.checkpoints)
        if self._cycles % 256 == 0 and not self._process.is_alive():
            raise RuntimeError(f"the learner process died (exit code "
                               f"{self._process.exitcode})")

    def metrics(self) -> dict[str, float]:
        """Metric means since the last row, from the learner's running sums."""
        count, sums = float(self._stats[_COUNT]), self._stats[_SUMS:_BUSY].clone()
        last_count, last_sums = self._seen
        self._seen = (count, sums)
        if count == last_count:
            return {}
        means = ((sums - last_sums).float() / (count - last_count)).tolist()
        return dict(zip(METRIC_KEYS, means, strict=True))

    # -- what is persisted -------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """The learner's agent, buffer and counts, covering every transition sent so far."""
        self._transitions.put(("state",))
        state = self._reply("did not send its state")
        state["actor_act_gen"] = self.agent.state_dict()["act_gen"]
        return state

    def snapshot(self, env_steps: int) -> dict[str, Any]:
        return snapshot_payload(self.agent, env_steps, self.config)

    def finish(self) -> None:
        pass

    def summary(self) -> dict[str, Any]:
        busy = float(self._stats[_BUSY]) - self._busy0
        active = float(self._stats[_ACTIVE])
        updates = self.updates
        session_updates = updates - self._first_updates
        return {
            "updates": updates,
            "transitions_received": int(self._stats[_RECEIVED]),
            # How often this session's actor took up new weights, and the last version held.
            "policy_reads": self._policy_reads,
            "policy_version": self._version // 2,
            "learner_threads": learner_threads(self.config),
            "max_updates_per_step": self.config.max_updates_per_step,
            # This session's updates per second from the learner's first update to its last,
            # and per second spent inside updates (its capacity when the cap does not hold it
            # back).
            "learner_updates_per_second": session_updates / active if active else None,
            "learner_busy_updates_per_second": session_updates / busy if busy else None,
        }


def _copy(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {k: np.array(v) for k, v in obs.items()}
    return np.array(obs)
