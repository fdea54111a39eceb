"""Stacked seeds: N seeds of one run trained in one process, as one stacked learner.

Each seed is a *lane*: an ordinary `ActorLoop` with its own env (seeded as the single run's),
its own minimum-time accounting, counters, logs and run directory, holding a `LaneHandle`
instead of a learner. The group drives the lanes in lockstep, one cycle at a time:

1. one stacked `act` for every lane's observation (seed k draws from its own act generator);
2. each lane's cycle: its env steps with its action, its counters and episode log advance,
   and its transition is handed to its `LaneHandle`;
3. the N transitions go into the stacked replay buffer at once, and the updates the sync
   schedule owes (every lane took the same env steps) run as stacked updates;
4. each lane's periodic duties (metrics row, evaluation, snapshot) at its own steps; a lane
   whose budget is spent finishes exactly as a single run does (last snapshot, checkpoint,
   `summary.json`) and stops stepping.

So seed k's lane repeats the single run with seed k: the same env stream, actions, batches and
noise (the stacked agent and buffer keep each seed's arithmetic and random draws separate).

Checkpoints are the group's: every `checkpoint_every` env steps (the lanes' common clock) each
running lane writes an ordinary checkpoint into its own run directory, then `stack.json` (the
same in every member) records which checkpoint of each seed belongs to that moment. A resumed
group loads those, so a group killed at any moment and resumed writes the same `episodes.csv`
per seed as an uninterrupted group, bar `wall_time`; and `mintime train --resume` of one
member continues that seed alone, from its own newest checkpoint.

A seed whose update is not finite is stopped (its `summary.json` says `diverged`, as does
`stack.json`); its slice of the stack goes on being computed but is never used again, and the
other seeds continue unchanged.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mintime.errors import UserError
from mintime.files import atomic_write_text
from mintime.learner import StackedLearner, divergence
from mintime.loops.actor import ActorLoop
from mintime.progress import ProgressBar
from mintime.runtime import stop_signals

#: The group's file, written into every member's run directory.
STACK_FILE = "stack.json"


class LaneHandle:
    """One seed's learner handle in a stack: its lane sees an ordinary learner, while the group
    acts and updates for every lane at once (the handle only passes the action in and the
    transition out)."""

    persists = True

    def __init__(self, learner: StackedLearner, lane: int, config: Any) -> None:
        self.learner = learner
        self.lane = lane
        self.config = config
        self.action: Any = None  # the group's action for this lane's next cycle
        self.transition: tuple[Any, ...] | None = None  # (obs, action, reward, next_obs, term)
        self.env_steps: tuple[int, int] = (0, 0)  # the last cycle's env steps, before and after
        self.stack_info: dict[str, Any] = {}

    @property
    def agent(self) -> Any:
        """This seed's policy as an ordinary agent (what `--eval-every` scores)."""
        return self.learner.lane_agent(self.lane)

    @property
    def updates(self) -> int:
        return self.learner.updates

    def start(self, resume_state: dict[str, Any] | None) -> None:
        del resume_state  # the group loads every lane's learner state at once

    def act(self, obs: Any) -> Any:
        del obs
        return self.action

    def observe(self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool,
                env_steps_before: int, env_steps: int, step: int) -> None:
        del step
        self.transition = (obs, action, reward, next_obs, terminated)
        self.env_steps = (env_steps_before, env_steps)

    def after_cycle(self, step: int) -> None:
        del step

    def metrics(self) -> dict[str, float]:
        return self.learner.take_metrics(self.lane)

    def state(self) -> dict[str, Any]:
        return self.learner.lane_state(self.lane)

    def snapshot(self, env_steps: int) -> dict[str, Any]:
        return self.learner.snapshot(self.lane, env_steps, self.config)

    def finish(self) -> None:
        pass

    def summary(self) -> dict[str, Any]:
        return {"stack": self.stack_info}

    def close(self) -> None:
        pass


def read_stack(run_dir: Path) -> dict[str, Any] | None:
    """A member's `stack.json` (None when the run was not stacked); a UserError if corrupt."""
    path = Path(run_dir) / STACK_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict) or not isinstance(data.get("seeds"), list):
            raise ValueError("no list of seeds")
    except (ValueError, OSError) as error:
        raise UserError(f"{path}: not a stack file ({error})") from None
    return data


class StackedRun:
    """The lanes of a stack and their stacked learner, driven in lockstep (module docstring).

    `lanes[k]` is seed `learner.run_seeds[k]`'s actor loop, built with a `LaneHandle` of
    `learner`; `members` are the run directories of the whole group, finished ones included
    (each gets `stack.json`); `stopped`: seeds stopped earlier ({seed: reason}).
    """

    def __init__(self, lanes: list[ActorLoop], learner: StackedLearner, members: list[Path],
                 device: str, quiet: bool = False, stopped: dict[str, str] | None = None,
                 group_seeds: list[int] | None = None) -> None:
        self.lanes = lanes
        self.learner = learner
        self.members = members
        self.device = device
        self.quiet = quiet
        self.seeds = learner.run_seeds
        self.group_seeds = group_seeds or list(self.seeds)
        self.stopped = dict(stopped or {})
        self.checkpoint_record: dict[str, Any] | None = None
        self._stop_signal: int | None = None
        self._throughput: dict[str, float] = {}
        for lane in lanes:
            lane.learner.stack_info = {"seeds": self.group_seeds, "device": device}

    # -- the run ---------------------------------------------------------------------------
    def train(self, states: list[dict[str, Any]] | None, resuming: bool) -> dict[int, int]:
        """Run every lane to its budget (or a stop signal); each seed's exit status."""
        try:
            return self._train(states, resuming)
        finally:
            for lane in self.lanes:
                lane.env.close()

    def _train(self, states: list[dict[str, Any]] | None, resuming: bool) -> dict[int, int]:
        lanes, learner = self.lanes, self.learner
        for k, lane in enumerate(lanes):
            lane.begin(None if states is None else states[k], resuming)
        if states is not None:
            learner.load_lane_states(states)
        for lane in lanes:
            lane.counters.updates = learner.updates
        config = lanes[0].config
        active = list(range(len(lanes)))
        statuses: dict[int, int] = {}
        every = config.checkpoint_every
        env_steps = lanes[0].counters.env_steps
        due = (env_steps // every + 1) * every
        self._start = (time.perf_counter(), sum(lane.counters.env_steps for lane in lanes),
                       learner.updates)
        self.write_stack()
        progress = ProgressBar(config.steps, min(lane.counters.step for lane in lanes),
                               self.quiet)

        def on_signal(signum: int) -> None:
            self._stop_signal = signum

        try:
            with stop_signals(on_signal):
                while self._stop_signal is None:
                    for k in [k for k in active if lanes[k].counters.step >= config.steps]:
                        statuses[self.seeds[k]] = lanes[k].finish()  # as a single run ends
                        active.remove(k)
                        self.write_stack()
                    if not active:
                        break
                    self._cycle(active)
                    for k, reason in self._update(active).items():
                        statuses[self.seeds[k]] = self._stop_diverged(k, reason)
                        active.remove(k)
                    for k in active:
                        lanes[k].counters.updates = learner.updates
                        lanes[k].duties(checkpoints=False)
                    if not active:
                        continue
                    env_steps = lanes[active[0]].counters.env_steps
                    if env_steps >= due:
                        self.checkpoint(active)
                        due = (env_steps // every + 1) * every
                    if env_steps % 64 == 0:
                        progress.update(min(lanes[k].counters.step for k in active),
                                        self.stats())
        finally:
            progress.close()
        if active:  # stopped by a signal: every running lane saves a checkpoint
            name = signal.Signals(self._stop_signal or signal.SIGTERM).name
            for k in active:
                statuses[self.seeds[k]] = lanes[k].finish(
                    (0, f"{name}: seed {self.seeds[k]} stopped at step "
                        f"{lanes[k].counters.step:,}; checkpoint saved"))
            self._record_checkpoint(active)
        self.write_stack()
        return statuses

    def _cycle(self, active: list[int]) -> None:
        """One stacked action, then each running lane's cycle with its own."""
        lanes = self.lanes
        obs = np.stack([np.asarray(lane.obs, dtype=np.float32) for lane in lanes])
        actions = self.learner.agent.act(obs)
        for k in active:
            lanes[k].learner.action = actions[k]
            lanes[k].cycle()

    def _update(self, active: list[int]) -> dict[int, str]:
        """The N transitions into the buffer (a stopped lane's slots get zeros: its buffer is
        never used again), then the updates owed; the running lanes that diverged."""
        lanes, learner = self.lanes, self.learner
        first = lanes[active[0]].learner.transition
        assert first is not None
        fields = []
        for i, value in enumerate(first):
            rows = [np.zeros_like(np.asarray(value, dtype=np.float32))] * len(lanes)
            for k in active:
                rows[k] = lanes[k].learner.transition[i]
            fields.append(np.stack(rows))
        learner.add(*fields)
        before, after = lanes[active[0]].learner.env_steps
        diverged: dict[int, str] = {}
        for _ in range(learner.updates_owed(before, after)):
            for k, reason in learner.update().items():
                if k in active and k not in diverged:
                    diverged[k] = reason
        return diverged

    def _stop_diverged(self, k: int, what: str) -> int:
        """Seed k's update was not finite: stop its lane, without saving (its last good
        checkpoint is kept), and report it (exit status 1, as a single run)."""
        lane = self.lanes[k]
        message = str(divergence(what, lane.counters.step, self.learner.updates,
                                 lane.run.checkpoints))
        lane.stop_without_saving({"diverged": message})
        self.stopped[str(self.seeds[k])] = f"diverged: {message}"
        print(f"seed {self.seeds[k]}: {message}", file=sys.stderr)
        self.write_stack()
        return 1

    # -- the group's files -----------------------------------------------------------------
    def checkpoint(self, active: list[int]) -> None:
        """Every running lane's checkpoint, then the record of which belong together."""
        for k in active:
            self.lanes[k].checkpoint()
        self._record_checkpoint(active)
        self.write_stack()

    def _record_checkpoint(self, active: list[int]) -> None:
        lanes = self.lanes
        self.checkpoint_record = {
            "env_steps": lanes[active[0]].counters.env_steps,
            "steps": {str(self.seeds[k]): lanes[k].counters.step for k in active}}

    def stats(self) -> dict[str, Any]:
        """The group's throughput this session: env steps and seed-updates per second."""
        t0, env0, updates0 = self._start
        elapsed = max(time.perf_counter() - t0, 1e-9)
        env_steps = sum(lane.counters.env_steps for lane in self.lanes) - env0
        seed_updates = (self.learner.updates - updates0) * len(self.lanes)
        return {"env_steps_per_second": env_steps / elapsed,
                "updates_per_second": seed_updates / elapsed, "wall_time": elapsed}

    def write_stack(self) -> None:
        """`stack.json` in every member's run directory (atomically)."""
        data = {"seeds": self.group_seeds, "run_dirs": [p.name for p in self.members],
                "device": self.device, "stack": len(self.seeds),
                "throughput": self.stats(), "stopped": self.stopped,
                "checkpoint": self.checkpoint_record}
        write_stack_files(self.members, data)


def write_stack_files(members: list[Path], data: dict[str, Any]) -> None:
    """`stack.json` (`data`) in every member's run directory, each atomically."""
    text = json.dumps(data, indent=2) + "\n"
    for path in members:
        atomic_write_text(Path(path) / STACK_FILE, text)
