"""`mintime learner`: the workstation's half of the local-remote split (ReLoD's remote-local).

    mintime learner --listen tcp://0.0.0.0:5555 --token SECRET --run-dir DIR [--resume]

The learner server waits for a robot side (`mintime train --mode remote-local --remote ...`),
takes the run's config and spaces from its hello, builds the one `mintime.learner.Learner`,
and then loops:

1. poll the socket for transitions (they arrive in order, each once) into the learner;
2. one SAC update when the learner's cap allows (`max_updates_per_step` per transition after
   the warm-up, as in `--mode async`);
3. publish the acting weights (version = updates done) at most every `PUBLISH_INTERVAL` s;
4. every `checkpoint_every` transitions: a checkpoint (the learner's state, the policy version,
   the robot's stream and hello), then `learner.json`, and only then the robot is told the
   transitions are persisted (it may drop them).

Killed at any moment and restarted with `--resume`, it continues from its newest checkpoint and
the robot resends what came after it, so `transitions_received` ends equal to the robot's
`transitions_sent`. When the robot's run ends (its pings say done and everything is here) the
learner checkpoints, writes `summary.json` and exits. Ctrl-C / SIGTERM: checkpoint, then exit.
A non-finite loss: exit status 1 and one line naming the step (the transitions received), the
last good checkpoint kept, as in every mode.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mintime.config import TrainConfig
from mintime.errors import TrainingDiverged, UserError
from mintime.learner import LEARNER_STATE_KEYS, METRIC_KEYS, Learner, resolve_device
from mintime.remote.endpoints import LearnerEndpoint
from mintime.remote.payloads import policy_arrays, transition_checker, transition_rows
from mintime.remote.spaces import from_json_bytes, space_from_dict
from mintime.remote.wire import MessageError, token_from
from mintime.rundir import RunDir
from mintime.runtime import stop_signals

#: Seconds between two policy publications (each is a copy and a MAC of the weights).
PUBLISH_INTERVAL = 0.1
#: Seconds the learner keeps answering after the robot's run ended (its last acks).
LINGER = 2.0
#: What a learner's checkpoint must hold to be resumed (one that lacks any is skipped).
LEARNER_CHECKPOINT_KEYS = (*LEARNER_STATE_KEYS, "policy_version", "stream", "hello.config",
                           "hello.spaces", "log_offset", "wall_time")
LEARNER_COLUMNS = ("transitions_received", "updates", *METRIC_KEYS, "updates_per_second",
                   "wall_time")


class LearnerServer:
    """The Learner behind a `LearnerEndpoint`, with its own run directory.

    `configure` is called with the robot's config once it is known (the command sets the
    process's torch threads there)."""

    def __init__(self, listen: str, token: str, run_dir: str | Path, resume: bool = False,
                 checkpoint_every: int | None = None, quiet: bool = False,
                 configure: Callable[[TrainConfig], None] | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.quiet = quiet
        self.checkpoint_every = checkpoint_every
        self.configure = configure
        self.run: RunDir | None = None
        self.learner: Learner | None = None
        self.policy_version = 0
        self._stop: int | None = None
        state = stream = hello = None
        received = 0
        if resume:
            self.run = RunDir.open(self.run_dir)  # a UserError if there is no learner run here
            if (self.run.path / "episodes.csv").is_file():
                raise UserError(f"{self.run_dir} is the run directory of mintime train, not of "
                                f"a learner: continue it with mintime train --resume")
            state = self.run.load_checkpoint(LEARNER_CHECKPOINT_KEYS)
            if state is None:
                raise UserError(f"{self.run_dir} has no learner checkpoint yet; start it again "
                                "without --resume (after removing the directory)")
            stream, hello, received = (state["stream"], state["hello"],
                                       state["learner"]["received"])
        elif self.run_dir.exists() and any(self.run_dir.iterdir()):
            raise UserError(f"run directory {self.run_dir} already exists; continue the learner "
                            f"with --resume or choose another --run-dir")
        self.endpoint = LearnerEndpoint.bind(listen, token, resume_from=received, stream=stream,
                                             hello=hello, require_hello=True)
        if state is not None:
            self._start(hello, state)

    # -- set-up ------------------------------------------------------------------------------
    def _start(self, hello: dict[str, np.ndarray], state: dict[str, Any] | None) -> None:
        """Build the learner from the robot's config and spaces (and a checkpoint)."""
        try:
            config = TrainConfig.from_dict(from_json_bytes(hello["config"]), "the robot's hello")
            spaces = from_json_bytes(hello["spaces"])
            observation_space = space_from_dict(spaces["observation"])
            action_space = space_from_dict(spaces["action"])
        except (KeyError, TypeError, UserError, MessageError) as error:
            raise UserError(f"the robot's hello is not a run config ({error})") from None
        self.config = config
        if self.configure is not None:
            self.configure(config)
        self.learner = Learner(config, observation_space, action_space,
                               resolve_device(config.device))
        if state is None:  # (only once the learner could be built: nothing half-written)
            self.run = RunDir.create(self.run_dir, config)
        self.learner.checkpoints = self.run.checkpoints
        self.every = self.checkpoint_every or config.checkpoint_every
        if state is None:
            self.log = self.run.csv("metrics.csv", LEARNER_COLUMNS)
            self._wall0 = 0.0
        else:
            self.learner.load_state_dict(state)
            self.policy_version = state["policy_version"]
            self.log = self.run.csv("metrics.csv", LEARNER_COLUMNS, state["log_offset"])
            self._wall0 = state["wall_time"]
        # What the checkpoint holds: nothing for a new learner (the transitions that came
        # with the hello are added after this), the checkpoint's for a resumed one.
        self._persisted = self.learner.received
        self._start_time = time.perf_counter()
        self._updates0 = self.learner.updates
        self._say(f"learner: {config.env} ({config.formulation}) from robot stream "
                  f"{self.endpoint.stream}; {self._persisted:,} transitions so far")

    # -- the loop ----------------------------------------------------------------------------
    def serve(self) -> int:
        """Serve until the robot's run is done (or a stop signal). A TrainingDiverged
        propagates with nothing more written."""
        self._say(f"learner: listening on {self.endpoint.address}")
        if self.learner is not None:
            self._check_batches()
        try:
            with stop_signals(self._on_signal):
                self._serve()
        except TrainingDiverged:
            self._close()
            raise
        if self.learner is not None:
            self._checkpoint()
            self.run.save_snapshot(self.learner.received,
                                   self.learner.snapshot(self.learner.received))
            self.run.write_json("summary.json", self._summary())
        self._close()
        if self._stop is not None:
            name = signal.Signals(self._stop).name
            self._say(f"{name}: learner stopped; continue with: mintime learner --resume ...",
                      force=True)
        return 0

    def _serve(self) -> None:
        done_at: float | None = None
        last_publish = -math.inf
        while self._stop is None:
            learner = self.learner
            can_update = learner is not None and learner.updates < learner.updates_allowed()
            batches = self.endpoint.poll(0.0 if can_update else 0.05)
            if learner is None and self.endpoint.hello is not None:
                try:
                    self._start(self.endpoint.hello, None)
                except UserError as error:  # a signed hello that is no run config: wait on
                    self.endpoint.reject_hello(str(error))
                    continue
                self._check_batches()
                learner = self.learner
            if learner is None:
                continue
            for batch in batches:
                for transition in transition_rows(batch.arrays):
                    learner.add(*transition)
            if learner.updates < learner.updates_allowed():
                learner.update(step=learner.received)
            now = time.perf_counter()
            if learner.updates > self.policy_version and now - last_publish > PUBLISH_INTERVAL:
                self.policy_version = learner.updates
                self.endpoint.publish_policy(self.policy_version, policy_arrays(learner.agent))
                last_publish = now
            if learner.received - self._persisted >= self.every:
                self._checkpoint()
            if self.endpoint.robot_done and done_at is None:
                self._checkpoint()  # everything the robot sent, persisted: it may finish
                done_at = now
            if done_at is not None and now - done_at > LINGER:
                return

    def _check_batches(self) -> None:
        """From now on the endpoint refuses batches that are not of the hello's task."""
        spaces = from_json_bytes(self.endpoint.hello["spaces"])
        self.endpoint.check_batch = transition_checker(space_from_dict(spaces["observation"]),
                                                       space_from_dict(spaces["action"]))

    def _on_signal(self, signum: int) -> None:
        self._stop = signum

    # -- files -------------------------------------------------------------------------------
    def _wall(self) -> float:
        return self._wall0 + time.perf_counter() - self._start_time

    def _checkpoint(self) -> None:
        """Checkpoint, then `learner.json`, then tell the robot: in that order, so a crash in
        between only makes the robot resend what the next learner already holds."""
        received = self.learner.received
        self._log_metrics()
        self.run.save_checkpoint(received, {
            **self.learner.state_dict(), "policy_version": self.policy_version,
            "stream": self.endpoint.stream, "hello": self.endpoint.hello,
            "log_offset": self.log.offset(), "wall_time": self._wall()})
        self.run.write_json("learner.json", self._learner_json(received))
        self.endpoint.ack_persisted(received)
        self._persisted = received

    def _learner_json(self, persisted: int) -> dict[str, Any]:
        return {"transitions_received": self.endpoint.transitions_received,
                "transitions_persisted": persisted, "updates": self.learner.updates,
                "policy_version": self.policy_version, "stream": self.endpoint.stream,
                "duplicates": self.endpoint.duplicates, "rejected": self.endpoint.rejected}

    def _updates_per_second(self) -> float | None:
        elapsed = time.perf_counter() - self._start_time
        return (self.learner.updates - self._updates0) / elapsed if elapsed > 0 else None

    def _log_metrics(self) -> None:
        self.log.write({"transitions_received": self.learner.received,
                        "updates": self.learner.updates,
                        "updates_per_second": self._updates_per_second(),
                        "wall_time": self._wall(), **self.learner.take_metrics()})

    def _summary(self) -> dict[str, Any]:
        return {"env": self.config.env, "formulation": self.config.formulation,
                "seed": self.config.seed, **self._learner_json(self._persisted),
                "robot_done": self.endpoint.robot_done, "wall_time": self._wall(),
                "updates_per_second": self._updates_per_second()}

    def _close(self) -> None:
        if self.learner is not None:
            self.log.close()
        self.endpoint.close()

    def _say(self, text: str, force: bool = False) -> None:
        if force or not self.quiet:
            print(text, file=sys.stderr, flush=True)


# -- the `mintime learner` command ----------------------------------------------------------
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


def command(args: Any) -> int:
    """`mintime learner`: this process is the learner's, so its torch settings are set here."""
    from mintime.runtime import configure_torch

    if args.checkpoint_every is not None and args.checkpoint_every <= 0:
        raise UserError(f"--checkpoint-every must be positive, got {args.checkpoint_every}")
    server = LearnerServer(args.listen, token_from(args), args.run_dir, args.resume,
                           args.checkpoint_every, args.quiet,
                           configure=lambda config: configure_torch(config.threads))
    try:
        return server.serve()
    except TrainingDiverged as error:
        print(f"mintime learner: {error}", file=sys.stderr)
        return 1
