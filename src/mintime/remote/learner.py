"""`mintime learner`: the workstation's half of the local-remote split (ReLoD's remote-local).

    mintime learner --listen tcp://0.0.0.0:5555 --token SECRET --run-dir DIR [--resume]

The learner waits for a robot side (`mintime train --mode remote-local --remote ...`), takes the
run's config and spaces from its hello, builds the agent and the replay buffer, and then loops:

1. poll the socket for transitions (they arrive in order, each once) into the replay buffer;
2. one SAC update when the cap allows (at most `max_updates_per_step` per transition after the
   warm-up, as in `--mode async`);
3. publish the acting weights (version = updates done) at most every `PUBLISH_INTERVAL` s;
4. every `checkpoint_every` transitions: a checkpoint (agent, optimizers, buffer, counters,
   policy version, the robot's stream and hello), then `learner.json`, and only then the
   robot is told the transitions are persisted (it may drop them).

Killed at any moment and restarted with `--resume`, it continues from its newest checkpoint and
the robot resends what came after it, so `transitions_received` ends equal to the robot's
`transitions_sent`. When the robot's run ends (its pings say done and everything is here) the
learner checkpoints, writes `summary.json` and exits. Ctrl-C / SIGTERM: checkpoint, then exit.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from mintime.config import TrainConfig
from mintime.errors import UserError
from mintime.remote.endpoints import LearnerEndpoint, TransitionBatch
from mintime.remote.payloads import policy_arrays, transition_rows
from mintime.remote.spaces import from_json_bytes, json_bytes, space_from_dict
from mintime.remote.wire import MessageError
from mintime.rundir import RunDir

#: Seconds between two policy publications (each is a copy and a MAC of the weights).
PUBLISH_INTERVAL = 0.1
#: Seconds the learner keeps answering after the robot's run ended (its last acks).
LINGER = 2.0
LEARNER_COLUMNS = ("transitions_received", "updates", "critic_loss", "actor_loss", "alpha_loss",
                   "alpha", "entropy", "q_mean", "updates_per_second", "wall_time")


def robot_hello(config: TrainConfig, observation_space: Any, action_space: Any
                ) -> dict[str, np.ndarray]:
    """What the robot side says first: its run's config and its task's spaces."""
    from mintime.remote.spaces import space_to_dict

    return {"config": json_bytes(config.to_dict()),
            "spaces": json_bytes({"observation": space_to_dict(observation_space),
                                  "action": space_to_dict(action_space)})}


class RemoteLearner:
    def __init__(self, listen: str, token: str, run_dir: str | Path, resume: bool = False,
                 checkpoint_every: int | None = None, quiet: bool = False) -> None:
        self.run_dir = Path(run_dir)
        self.quiet = quiet
        self.checkpoint_every = checkpoint_every
        self.run: RunDir | None = None
        self.agent: Any = None
        self.state: dict[str, Any] | None = None
        self.updates = 0
        self.policy_version = 0
        self._stop: int | None = None
        stream = hello = None
        received = 0
        if resume:
            self.run = RunDir.open(self.run_dir)  # a UserError if there is no learner run here
            self.state = self.run.load_checkpoint()
            if self.state is None:
                raise UserError(f"{self.run_dir} has no learner checkpoint yet; start it again "
                                "without --resume (after removing the directory)")
            stream, hello, received = (self.state["stream"], self.state["hello"],
                                       self.state["received"])
        elif self.run_dir.exists() and any(self.run_dir.iterdir()):
            raise UserError(f"run directory {self.run_dir} already exists; continue the learner "
                            f"with --resume or choose another --run-dir")
        self.endpoint = LearnerEndpoint.bind(listen, token, resume_from=received, stream=stream,
                                             hello=hello, require_hello=True)
        if self.state is not None:
            self._configure(hello, self.state)

    # -- set-up ------------------------------------------------------------------------------
    def _configure(self, hello: dict[str, np.ndarray], state: dict[str, Any] | None) -> None:
        """Build the agent and replay buffer from the robot's config and spaces."""
        from mintime.loop import make_learner, resolve_device, seeds

        try:
            config = TrainConfig.from_dict(from_json_bytes(hello["config"]), "the robot's hello")
            spaces = from_json_bytes(hello["spaces"])
            task = SimpleNamespace(observation_space=space_from_dict(spaces["observation"]),
                                   action_space=space_from_dict(spaces["action"]))
        except (KeyError, TypeError, UserError, MessageError) as error:
            raise UserError(f"the robot's hello is not a run config ({error})") from None
        self.config = config
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        torch.set_flush_denormal(True)
        self.agent, self.buffer = make_learner(config, task, seeds(config.seed),
                                               resolve_device(config.device))
        self.every = self.checkpoint_every or config.checkpoint_every
        if state is None:
            self.run = RunDir.create(self.run_dir, config)
            self.log = self.run.csv("metrics.csv", LEARNER_COLUMNS)
            self._wall0 = 0.0
        else:
            self.agent.load_state_dict(state["agent"])
            self.buffer.load_state_dict(state["buffer"])
            torch.set_rng_state(state["torch_rng"])
            self.updates, self.policy_version = state["updates"], state["policy_version"]
            self.log = self.run.csv("metrics.csv", LEARNER_COLUMNS, state["log_offset"])
            self._wall0 = state["wall_time"]
        self._persisted = self.endpoint.transitions_received
        self._metric_sum = torch.zeros(6)
        self._metric_count = 0
        self._start = time.perf_counter()
        self._updates0 = self.updates
        self._say(f"learner: {config.env} ({config.formulation}) from robot stream "
                  f"{self.endpoint.stream}; {self._persisted:,} transitions so far")

    # -- the loop ----------------------------------------------------------------------------
    def serve(self) -> int:
        previous = {sig: signal.signal(sig, self._on_signal)
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        self._say(f"learner: listening on {self.endpoint.address}")
        done_at: float | None = None
        last_publish = -math.inf
        try:
            while self._stop is None:
                can_update = self.agent is not None and self.updates < self._allowed()
                batches = self.endpoint.poll(0.0 if can_update else 0.05)
                if self.agent is None and self.endpoint.hello is not None:
                    self._configure(self.endpoint.hello, None)
                for batch in batches:
                    self._add(batch)
                if self.agent is None:
                    continue
                if self.updates < self._allowed():
                    self._update()
                now = time.perf_counter()
                if self.updates > self.policy_version and now - last_publish > PUBLISH_INTERVAL:
                    self.policy_version = self.updates
                    self.endpoint.publish_policy(self.policy_version, policy_arrays(self.agent))
                    last_publish = now
                received = self.endpoint.transitions_received
                if received - self._persisted >= self.every:
                    self._checkpoint()
                if self.endpoint.robot_done and done_at is None:
                    self._checkpoint()  # everything the robot sent, persisted: it may finish
                    done_at = now
                if done_at is not None and now - done_at > LINGER:
                    break
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if self.agent is not None:
            self._checkpoint()
            self._save_snapshot()
            self.run.write_json("summary.json", self._summary())
        self.log_close()
        self.endpoint.close()
        if self._stop is not None:
            name = signal.Signals(self._stop).name
            self._say(f"{name}: learner stopped; continue with: mintime learner --resume ...",
                      force=True)
        return 0

    def _allowed(self) -> int:
        c, received = self.config, self.endpoint.transitions_received
        if received < c.warmup or len(self.buffer) < c.batch_size:
            return self.updates
        return max(self.updates, math.floor(c.max_updates_per_step * (received - c.warmup + 1)))

    def _add(self, batch: TransitionBatch) -> None:
        for obs, action, reward, next_obs, terminated in transition_rows(batch.arrays):
            self.buffer.add(obs, action, reward, next_obs, terminated)

    def _update(self) -> None:
        from mintime.loop import METRIC_KEYS

        metrics = self.agent.update(self.buffer.sample(self.config.batch_size))
        values = torch.stack([metrics[k] for k in METRIC_KEYS]).double().cpu()
        self.updates += 1
        if not bool(torch.isfinite(values).all()):
            raise RuntimeError(f"non-finite loss at update {self.updates:,}; the last good "
                               f"checkpoint in {self.run.checkpoints} is kept")
        self._metric_sum += values.float()
        self._metric_count += 1

    # -- files -------------------------------------------------------------------------------
    def _wall(self) -> float:
        return self._wall0 + time.perf_counter() - self._start

    def _checkpoint(self) -> None:
        """Checkpoint, then `learner.json`, then tell the robot: in that order, so a crash in
        between only makes the robot resend what the next learner already holds."""
        received = self.endpoint.transitions_received
        self._log_metrics(received)
        self.run.save_checkpoint(received, {
            "agent": self.agent.state_dict(), "buffer": self.buffer.state_dict(),
            "updates": self.updates, "received": received,
            "policy_version": self.policy_version, "stream": self.endpoint.stream,
            "hello": self.endpoint.hello, "torch_rng": torch.get_rng_state(),
            "log_offset": self.log.offset(), "wall_time": self._wall()})
        self.run.write_json("learner.json", self._learner_json(received))
        self.endpoint.ack_persisted(received)
        self._persisted = received

    def _learner_json(self, persisted: int) -> dict[str, Any]:
        return {"transitions_received": self.endpoint.transitions_received,
                "transitions_persisted": persisted, "updates": self.updates,
                "policy_version": self.policy_version, "stream": self.endpoint.stream,
                "duplicates": self.endpoint.duplicates, "rejected": self.endpoint.rejected}

    def _log_metrics(self, received: int) -> None:
        from mintime.loop import METRIC_KEYS

        elapsed = time.perf_counter() - self._start
        row: dict[str, Any] = {"transitions_received": received, "updates": self.updates,
                               "updates_per_second": (self.updates - self._updates0) / elapsed
                               if elapsed > 0 else None, "wall_time": self._wall()}
        if self._metric_count:
            row.update(zip(METRIC_KEYS, (self._metric_sum / self._metric_count).tolist(),
                           strict=True))
            self._metric_sum.zero_()
            self._metric_count = 0
        self.log.write(row)

    def _save_snapshot(self) -> None:
        received = self.endpoint.transitions_received
        self.run.save_snapshot(received, {"env_steps": received,
                                          "agent": type(self.agent).__name__,
                                          "policy": self.agent.policy_state_dict(),
                                          "config": self.config.to_dict()})

    def _summary(self) -> dict[str, Any]:
        elapsed = time.perf_counter() - self._start
        return {"env": self.config.env, "formulation": self.config.formulation,
                "seed": self.config.seed, **self._learner_json(self._persisted),
                "robot_done": self.endpoint.robot_done, "wall_time": self._wall(),
                "updates_per_second": (self.updates - self._updates0) / elapsed
                if elapsed > 0 else None}

    def log_close(self) -> None:
        with contextlib.suppress(AttributeError):
            self.log.close()

    def _on_signal(self, signum: int, frame: Any) -> None:
        del frame
        self._stop = signum

    def _say(self, text: str, force: bool = False) -> None:
        if force or not self.quiet:
            print(text, file=sys.stderr, flush=True)


def add_arguments(parser: Any) -> None:
    parser.add_argument("--listen", required=True, metavar="ADDRESS",
                        help="where to listen, e.g. tcp://0.0.0.0:5555")
    parser.add_argument("--token", metavar="SECRET",
                        help="the shared token (default: the MINTIME_TOKEN environment variable)")
    parser.add_argument("--run-dir", required=True, metavar="DIR",
                        help="the learner's run directory (checkpoints, snapshots, learner.json)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the learner in --run-dir from its newest checkpoint")
    parser.add_argument("--checkpoint-every", type=int, metavar="N",
                        help="transitions between checkpoints (default: the robot run's "
                             "--checkpoint-every); the robot keeps this many in memory")
    parser.add_argument("--quiet", action="store_true")


def token_from(args: Any) -> str:
    """`--token`, else $MINTIME_TOKEN (which `ps` does not show); a UserError if neither."""
    import os

    token = args.token or os.environ.get("MINTIME_TOKEN", "")
    if not token:
        raise UserError("--token SECRET (or the MINTIME_TOKEN environment variable) is needed")
    return token


def command(args: Any) -> int:
    if args.checkpoint_every is not None and args.checkpoint_every <= 0:
        raise UserError(f"--checkpoint-every must be positive, got {args.checkpoint_every}")
    learner = RemoteLearner(args.listen, token_from(args), args.run_dir, args.resume,
                            args.checkpoint_every, args.quiet)
    return learner.serve()
