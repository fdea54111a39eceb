"""Real-time and asynchronous training loops: `--realtime`, `--mode async`, `--mode eval`.

All three reuse :class:`mintime.loop.Trainer` (counters, logs, checkpoints, signals, summary)
and replace only one control cycle (:meth:`RealtimeTrainer._iteration`):

1. wait for the cycle's start (:class:`mintime.realtime.Rate`, with `--realtime`);
2. act on the observation in hand and send the action (`env.step`, `--action-repeat` times);
3. hand the transition on (`_store`: the replay buffer and the update schedule in sync mode,
   the learner's queue in async mode, nowhere in eval mode);
4. write the cycle's `timing.csv` row; async: pick up new policy weights if there are any.

Async mode (Acme's actor / learner split): the learner process owns the replay buffer and the
SAC updates. The actor and the learner meet only through

- one `multiprocessing` queue, actor -> learner: transitions, and in the same stream the
  requests for the learner's state (so a state reply covers exactly the transitions sent
  before the request), and a reply queue back;
- shared memory, learner -> actor: the actor network's parameters as one flat tensor under a
  seqlock (a version counter, odd while being written), and a small statistics tensor
  (updates, metric sums, a divergence flag). The actor reads the version between cycles and
  copies the weights only when it changed; it never waits for the learner.

Async runs are not bit-reproducible (how many updates happen between two cycles depends on
the machine); sync runs, with or without `--realtime`, make the same random draws in the same
order as the plain Trainer.
"""

from __future__ import annotations

import contextlib
import copy
import gc
import math
import os
import queue
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mintime.config import TrainConfig
from mintime.errors import UserError
from mintime.loop import METRIC_KEYS, Trainer, TrainingDiverged, make_learner, resolve_device, seeds
from mintime.realtime import (
    TIMING_COLUMNS,
    Rate,
    Tick,
    TimingStats,
    release_realtime_priority,
    request_realtime_priority,
)

#: Seconds the actor waits for the learner's state at a checkpoint before declaring it dead.
STATE_TIMEOUT = 300.0
#: The learner process runs this much nicer than the actor (a lower scheduling priority).
LEARNER_NICENESS = 10
#: The statistics tensor the learner shares: [updates, diverged, metric count, metric sums...,
#: seconds spent updating, transitions received].
_UPDATES, _DIVERGED, _COUNT, _SUMS = 0, 1, 2, 3
_BUSY = _SUMS + len(METRIC_KEYS)
_RECEIVED = _BUSY + 1
_ACTIVE = _RECEIVED + 1  # seconds from this session's first update to its latest
_STATS_SIZE = _ACTIVE + 1


def trainer_class(config: TrainConfig) -> type[Trainer]:
    """The loop for this config: the plain synchronous Trainer unless real time or another
    mode is asked for."""
    if config.mode == "async":
        return AsyncTrainer
    if config.mode == "remote-local":
        from mintime.remote.robot import RemoteLocalTrainer

        return RemoteLocalTrainer
    if config.mode == "remote":
        from mintime.remote.env_server import RemoteTrainer

        return RemoteTrainer
    if config.mode == "eval":
        return EvalRunner
    if config.realtime or config.action_repeat != 1:
        return RealtimeTrainer
    return Trainer


def check_mode(config: TrainConfig, env: Any) -> None:
    """Refuse, before anything is written, what the chosen mode cannot do with this task."""
    if config.mode == "eval":
        policy = _load_policy(config.policy)
        obs_dim = int(np.prod(env.observation_space.shape or (0,)))
        act_dim = int(np.prod(env.action_space.shape))
        dims = (getattr(policy, "obs_dim", obs_dim), getattr(policy, "act_dim", act_dim))
        if dims != (obs_dim, act_dim):
            raise UserError(f"--policy {config.policy}: its (obs_dim, act_dim) {dims} do not "
                            f"fit {config.env}'s {(obs_dim, act_dim)}")


def _load_policy(path: str | None) -> Any:
    from mintime.evaluate import load_policy

    if not path or not Path(path).is_file():
        raise UserError(f"--policy {path}: no such snapshot file")
    return load_policy(Path(path))


class RealtimeTrainer(Trainer):
    """The synchronous Trainer, one fixed-period cycle at a time, with `timing.csv`.

    With `--action-repeat K` a cycle steps the env K times with its action (fewer when the
    episode ends) and stores one transition: the first observation, the action, the summed
    reward, the last observation and its `terminated`. `env_steps` and `step` count env steps
    as always; the update schedule counts the `--update-every` multiples `env_steps` crossed.
    """

    def __init__(self, config: TrainConfig, run: Any, quiet: bool = False,
                 token: str | None = None) -> None:
        super().__init__(config, run, quiet, token)
        # A robot task with realtime on paces its own command cycles (its dt, its action
        # repeat): the loop then only measures them, never waits a second time.
        self.task_paced = bool(getattr(self.env.unwrapped, "paces_itself", False))
        clock = config.realtime and not self.task_paced
        self.rate = Rate(config.dt) if clock else None
        self.timing = TimingStats(config.dt if clock else None)
        self._cycles = 0
        self._last_overrun_report = -math.inf
        self.scheduler = "normal"  # the control thread's: "fifo" with --realtime-priority

    # -- logs and state ---------------------------------------------------------------------
    def _open_logs(self, offsets: dict[str, int] | None) -> None:
        super()._open_logs(offsets)
        cut = None if offsets is None else offsets.get("timing", 0)
        self.timing_log = self.run.csv("timing.csv", TIMING_COLUMNS, cut)

    def _state(self) -> dict[str, Any]:
        state = super()._state()
        state["logs"]["timing"] = self.timing_log.offset()
        return state

    def _close_logs(self) -> None:
        super()._close_logs()
        self.timing_log.close()

    def train(self, resume_state: dict[str, Any] | None = None, resuming: bool = False) -> int:
        if self.rate is not None or self.task_paced:
            if self.rate is not None:
                self.rate.restart()  # a resumed run's clock starts on its first cycle
            # A full garbage collection walks every object (torch's and gymnasium's modules
            # included: tens of ms). Objects alive now are frozen out of it, so a collection
            # in the loop only walks what the loop allocated.
            gc.collect()
            gc.freeze()
            if self.config.realtime_priority:
                self.scheduler = request_realtime_priority()
        try:
            return super().train(resume_state, resuming)
        finally:
            if self.scheduler == "fifo":
                release_realtime_priority()

    def summary(self) -> dict[str, Any]:
        out = super().summary()
        out["mode"] = self.config.mode
        out["realtime"] = self.config.realtime
        out["action_repeat"] = self.config.action_repeat
        out["timing"] = self.timing.summary()  # this session: since the start or the resume
        out["timing"]["scheduler"] = self.scheduler
        if self.task_paced:  # the task's own clock counted its late command cycles
            out["timing"]["task_overruns"] = int(self.env.unwrapped.overruns)
        return out

    # -- one control cycle ------------------------------------------------------------------
    def _act(self, obs: Any) -> np.ndarray:
        return self.agent.act(obs)

    def _iteration(self) -> None:
        c = self.counters
        if self.rate is not None:
            tick = self.rate.wait_next()
        else:
            now = time.perf_counter()
            tick = Tick(self._cycles, now, now)
        self._cycles += 1
        obs = self.obs
        action = self._act(obs)
        latency = time.perf_counter() - tick.actual  # observation in hand -> action sent
        reward_sum, env_steps_before = 0.0, c.env_steps
        for _ in range(self.config.action_repeat):
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            reward_sum += float(reward)
            c.env_steps += 1
            c.step += 1
            if info.get("timeout"):
                c.step += self.reset_penalty
            episode = info.get("task_episode")
            if episode is not None:
                self._log_episode(episode)
            if terminated or truncated:
                break
        # At a timeout next_obs is the observation reached *before* the reset, and the
        # transition is not terminal: the learner bootstraps from it.
        self._store(obs, action, reward_sum, next_obs, terminated, env_steps_before)
        if terminated or truncated:
            self._apply_curriculum()
            self.obs = self.env.reset()[0]
        else:
            self.obs = next_obs
        self.timing.add(tick, latency)
        self.timing_log.write({"step": c.step, "scheduled": tick.scheduled,
                               "actual": tick.actual, "latency": latency})
        if self.rate is not None and tick.lateness > self.rate.tolerance:
            self._report_overrun(tick)
        self._between_cycles()

    def _store(self, obs: Any, action: np.ndarray, reward: float, next_obs: Any,
               terminated: bool, env_steps_before: int) -> None:
        """Sync mode: the replay buffer, then the updates that fall due (as the Trainer)."""
        config, c = self.config, self.counters
        self.buffer.add(obs, action, reward, next_obs, terminated)
        due = (c.env_steps // config.update_every) - (env_steps_before // config.update_every)
        for _ in range(due):
            if c.env_steps >= config.warmup and len(self.buffer) >= config.batch_size:
                self._update()

    def _between_cycles(self) -> None:
        """Work done after a cycle's action went out (async: picking up new weights)."""

    def _report_overrun(self, tick: Tick) -> None:
        """An over-run is counted (`timing.csv`, the summary) and reported on stderr, at most
        once a second so that a slow machine does not flood the terminal."""
        now = time.perf_counter()
        if now - self._last_overrun_report >= 1.0:
            self._last_overrun_report = now
            print(f"over-run: cycle at step {self.counters.step:,} started "
                  f"{tick.lateness * 1e3:.1f} ms late (dt {self.config.dt * 1e3:g} ms; "
                  f"{self.rate.overruns} over-run(s) so far)", file=sys.stderr)


class EvalRunner(RealtimeTrainer):
    """`--mode eval`: act with a snapshot's policy (deterministic), no learning.

    Writes episodes.csv, metrics.csv, timing.csv and summary.json; no checkpoints or snapshots
    (an interrupted evaluation starts again from step 0 on `--resume`).
    """

    keeps_buffer = False

    def __init__(self, config: TrainConfig, run: Any, quiet: bool = False,
                 token: str | None = None) -> None:
        super().__init__(config, run, quiet, token)
        self.agent = _load_policy(config.policy)

    def _act(self, obs: Any) -> np.ndarray:
        return self.agent.act(obs, deterministic=True)

    def _store(self, *args: Any) -> None:
        del args

    def _checkpoint(self) -> None:
        pass

    def _save_snapshot(self) -> None:
        pass

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "policy": self.config.policy}


# -- async mode ----------------------------------------------------------------------------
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


def _policy_params(agent: Any) -> list[torch.Tensor]:
    """What acting reads: the actor's parameters (and a pixel agent's encoder's)."""
    from mintime.remote.payloads import acting_modules

    return [p.data for m in acting_modules(agent).values() for p in m.parameters()]


def learner_threads(config: TrainConfig) -> int:
    return config.learner_threads or max(1, (os.cpu_count() or 2) - 1)


def learner_main(config_dict: dict[str, Any], spaces: dict[str, Any], init: dict[str, Any] | None,
                 transitions: Any, replies: Any, policy: SharedPolicy, stats: torch.Tensor,
                 parent: int) -> None:
    """The learner process: replay buffer and SAC updates, at most `max_updates_per_step`
    updates per transition received, publishing the actor's weights after each update."""
    from types import SimpleNamespace

    # The terminal's Ctrl-C reaches the whole process group: the actor decides when to stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # Background work: when the cores are contended the actor's cycle wins, not an update.
    with contextlib.suppress(OSError):
        os.nice(LEARNER_NICENESS)
    config = TrainConfig.from_dict(config_dict)
    torch.set_flush_denormal(True)
    torch.set_num_threads(learner_threads(config))
    device = resolve_device(config.device)
    # The task's spaces, not the task: on a robot (or a remote env) there is only one.
    agent, buffer = make_learner(config, SimpleNamespace(**spaces), seeds(config.seed), device)
    updates = received = 0
    if init is not None:
        agent.load_state_dict(init["agent"])
        buffer.load_state_dict(init["buffer"])
        updates, received = init["updates"], init["received"]
        policy.publish(_policy_params(agent))
    stats[_UPDATES] = updates
    stats[_RECEIVED] = received
    replies.put({"ready": True})
    keys = METRIC_KEYS
    diverged = False
    first_update: float | None = None
    while True:
        if received >= config.warmup and len(buffer) >= config.batch_size and not diverged:
            allowed = math.floor(config.max_updates_per_step * (received - config.warmup + 1))
        else:
            allowed = updates
        try:  # wait for data only when no update is allowed
            message = transitions.get(timeout=0.1) if updates >= allowed else \
                transitions.get_nowait()
        except queue.Empty:
            message = None
        if message is not None:
            kind = message[0]
            if kind == "t":
                buffer.add(*message[1:])
                received += 1
                stats[_RECEIVED] = received
            elif kind == "state":
                # put() pickles later, in a feeder thread, while updates go on: copy now.
                replies.put({"agent": copy.deepcopy(agent.state_dict()),
                             "buffer": buffer.state_dict(copy=True),
                             "updates": updates, "received": received})
            elif kind == "stop":
                replies.put({"updates": updates, "received": received})
                return
            continue
        if updates < allowed:
            start = time.perf_counter()
            if first_update is None:
                first_update = start
            metrics = agent.update(buffer.sample(config.batch_size))
            values = torch.stack([metrics[k] for k in keys]).double().cpu()
            updates += 1
            if not bool(torch.isfinite(values).all()):
                diverged = True
                stats[_DIVERGED] = 1
            else:
                policy.publish(_policy_params(agent))
                stats[_SUMS:_BUSY] += values
                stats[_COUNT] += 1
            stats[_UPDATES] = updates
            now = time.perf_counter()
            stats[_BUSY] += now - start
            stats[_ACTIVE] = now - first_update
        elif os.getppid() != parent:  # the actor is gone
            return


class AsyncTrainer(RealtimeTrainer):
    """`--mode async`: this process acts; a learner process (spawned) learns."""

    keeps_buffer = False  # the learner process holds the replay buffer

    def __init__(self, config: TrainConfig, run: Any, quiet: bool = False,
                 token: str | None = None) -> None:
        super().__init__(config, run, quiet, token)
        self._params = _policy_params(self.agent)
        self._policy = SharedPolicy(self._params)
        self._stats = torch.zeros(_STATS_SIZE, dtype=torch.float64).share_memory_()
        self._version = 0
        self._policy_reads = 0  # new weights picked up (the summary's policy_reads)
        self._seen = (0, torch.zeros(len(METRIC_KEYS), dtype=torch.float64))
        self._learner: Any = None

    def train(self, resume_state: dict[str, Any] | None = None, resuming: bool = False) -> int:
        import torch.multiprocessing as mp

        context = mp.get_context("spawn")
        self._transitions, self._replies = context.Queue(), context.Queue()
        init = None
        if resume_state is not None:
            init = {"agent": resume_state["agent"], "buffer": resume_state["buffer"],
                    **resume_state["learner"]}
        self._learner = context.Process(
            target=learner_main, name="mintime-learner", daemon=True,
            args=(self.config.to_dict(), {"observation_space": self.env.observation_space,
                                          "action_space": self.env.action_space},
                  init, self._transitions, self._replies, self._policy, self._stats,
                  os.getpid()))
        self._learner.start()
        self._wait_ready()  # start-up (imports, a resumed buffer) is not a control cycle
        self._learner_start = (time.perf_counter(), float(self._stats[_BUSY]))
        try:
            return super().train(resume_state, resuming)
        finally:
            self._stop_learner()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + STATE_TIMEOUT
        while True:
            try:
                self._replies.get(timeout=1.0)
                return
            except queue.Empty:
                if not self._learner.is_alive() or time.monotonic() > deadline:
                    raise RuntimeError("the learner process did not start") from None

    def _stop_learner(self) -> None:
        if self._learner is None:
            return
        if self._learner.is_alive():
            self._transitions.put(("stop",))
            with _suppress_empty():
                self._final = self._replies.get(timeout=30)
            self._learner.join(timeout=10)
        if self._learner.is_alive():
            self._learner.terminate()
            self._learner.join()
        self._learner = None

    # -- the two ends of the pipe -----------------------------------------------------------
    def _store(self, obs: Any, action: np.ndarray, reward: float, next_obs: Any,
               terminated: bool, env_steps_before: int) -> None:
        del env_steps_before
        # put() hands the message to a feeder thread: the control loop never blocks here.
        # (pickled later by the feeder thread: copies, in case the env reuses its arrays)
        self._transitions.put(("t", _copy(obs), np.array(action), float(reward),
                               _copy(next_obs), bool(terminated)))

    def _between_cycles(self) -> None:
        version = self._policy.read_into(self._params, self._version)
        if version != self._version:
            self._policy_reads += 1
            self._version = version
        if self._stats[_DIVERGED] > 0:
            raise TrainingDiverged(
                f"non-finite loss in the learner by step {self.counters.step:,} (update "
                f"{int(self._stats[_UPDATES]):,}); stopped, the last good checkpoint in "
                f"{self.run.checkpoints} is kept")
        if self._cycles % 256 == 0 and not self._learner.is_alive():
            raise RuntimeError(f"the learner process died (exit code "
                               f"{self._learner.exitcode})")
        self.counters.updates = int(self._stats[_UPDATES])

    def _update(self) -> None:
        raise AssertionError("async mode updates in the learner process")

    def _learner_state(self) -> dict[str, Any]:
        """The learner's agent, buffer and counters, covering every transition sent so far."""
        self._transitions.put(("state",))
        deadline = time.monotonic() + STATE_TIMEOUT
        while True:
            try:
                return self._replies.get(timeout=1.0)
            except queue.Empty:
                if not self._learner.is_alive() or time.monotonic() > deadline:
                    raise RuntimeError("the learner process did not send its state") from None

    def _state(self) -> dict[str, Any]:
        learner = self._learner_state()
        self.counters.updates = learner["updates"]
        state = super()._state()
        state["agent"] = learner["agent"]
        state["buffer"] = learner["buffer"]
        state["learner"] = {"updates": learner["updates"], "received": learner["received"]}
        # The actor's exploration noise is its own generator's (the learner's agent never acts).
        state["actor_act_gen"] = self.agent._act_gen.get_state()
        return state

    def _log_metrics(self) -> None:
        # Metric means since the last row, from the learner's running sums.
        count, sums = float(self._stats[_COUNT]), self._stats[_SUMS:_BUSY].clone()
        last_count, last_sums = self._seen
        self._seen = (count, sums)
        self._metric_count = int(count - last_count)
        self._metric_sum = (sums - last_sums).float().to(self._metric_sum.device)
        self.counters.updates = int(self._stats[_UPDATES])
        super()._log_metrics()

    def summary(self) -> dict[str, Any]:
        out = super().summary()
        busy = float(self._stats[_BUSY]) - self._learner_start[1]
        active = float(self._stats[_ACTIVE])
        updates = int(self._stats[_UPDATES])
        session_updates = updates - getattr(self, "_first_updates", 0)
        out["updates"] = updates
        out["transitions_received"] = int(self._stats[_RECEIVED])
        # How often this session's actor took up new weights, and the last version it holds.
        out["policy_reads"] = self._policy_reads
        out["policy_version"] = self._version // 2
        out["learner_threads"] = learner_threads(self.config)
        out["max_updates_per_step"] = self.config.max_updates_per_step
        # This session's updates per second from the learner's first update to its last, and
        # per second spent inside updates (its capacity when the cap does not hold it back).
        out["learner_updates_per_second"] = session_updates / active if active else None
        out["learner_busy_updates_per_second"] = session_updates / busy if busy else None
        return out

    def _restore(self, state: dict[str, Any]) -> None:
        super()._restore(state)
        self._first_updates = state["learner"]["updates"]
        self.agent._act_gen.set_state(state["actor_act_gen"])


def _copy(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {k: np.array(v) for k, v in obs.items()}
    return np.array(obs)


class _suppress_empty:
    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: Any, value: Any, tb: Any) -> bool:
        return kind is queue.Empty
