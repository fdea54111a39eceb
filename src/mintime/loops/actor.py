"""The actor loop: the only place an env meets an agent, written once for every mode.

Each cycle: (with a pacer) wait for the cycle's start; act on the observation in hand; step
the env with that action (`--action-repeat` times, fewer when the episode ends); hand the one
transition to the learner handle; reset when the episode ended; (with a pacer) write the
cycle's `timing.csv` row; then let the handle pick up new weights. Two counters (issue "SAC
... mintime train"):

- `env_steps` counts env steps; `--warmup` and `--update-every` count these.
- `step` counts what the run's budget counts (`--budget-counter`, the task's by default):
  with `step`, env steps plus the reset penalty charged at each timeout (a reset costs real
  time; the paper's simulation code charged its step budget this way: the simulated tasks);
  with `env_steps`, env steps only (Table 2's robot budgets), so `step` == `env_steps`.
  `--steps`, `--save-every`, `--checkpoint-every`, `--log-every` and `--eval-every` count
  these. Either way a min-time task episode's length and return in episodes.csv include the
  penalty of each of its timeouts (the formulation's accounting).

The modes differ only in the learner handle passed in (`mintime.loops.handles`) and the env
(a local task, or one whose GoalEnv is on an env server): the loop never asks which.

A checkpoint captures everything (the learner's state, the env's, every RNG, the counters, the
observation in hand, how much of each log was written), so a sync run killed at any moment and
resumed writes the same `episodes.csv` as an uninterrupted run, bar `wall_time`.
"""

from __future__ import annotations

import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from mintime.config import TrainConfig
from mintime.curriculum import parse_curriculum
from mintime.learner import METRIC_KEYS, seeds
from mintime.loops.handles import LearnerHandle, LearnerLost
from mintime.progress import ProgressBar
from mintime.realtime import TIMING_COLUMNS, Pacer
from mintime.rundir import RunDir
from mintime.runtime import stop_signals

EPISODE_COLUMNS = ("step", "env_steps", "episode", "return", "length", "timeouts", "wall_time",
                   "steps_to_goal", "steps_on_goal")
METRIC_COLUMNS = ("step", "env_steps", "updates", "episodes", *METRIC_KEYS,
                  "return_recent", "steps_per_second", "updates_per_second", "wall_time",
                  "goal_parameter")
#: Episodes in the "recent" window of the progress bar, metrics and the summary.
RECENT_EPISODES = 20
#: Exit status of a run a robot's safety stop ended (the checkpoint before it is kept).
SAFETY_STOP_STATUS = 4
#: Exit status of a run stopped by `--on-learner-loss stop` (the checkpoint is kept).
LEARNER_LOST_STATUS = 3


@dataclass
class Counters:
    step: int = 0
    env_steps: int = 0
    episodes: int = 0
    updates: int = 0
    wall_time: float = 0.0  # seconds of training, summed over resumes


class ActorLoop:
    """Steps `env`, acts through `learner`, keeps the counters and the run directory's logs.

    `pacer`: the real-time clock and `timing.csv` (`--realtime`, `--action-repeat`, every mode
    but plain sync); None: cycles run back to back, unmeasured.
    """

    def __init__(self, config: TrainConfig, run: RunDir, env: Any, learner: LearnerHandle,
                 pacer: Pacer | None = None, quiet: bool = False) -> None:
        self.config = config
        self.run = run
        self.env = env
        self.learner = learner
        self.pacer = pacer
        self.quiet = quiet
        # A robot task with realtime on paces its own command cycles (its dt, its action
        # repeat): the loop then only measures them, never waits a second time.
        self.task_paced = bool(getattr(env.unwrapped, "paces_itself", False))
        self.curriculum = parse_curriculum(config.curriculum) if config.curriculum else None
        self.goal_parameter: float | None = None
        # What a timeout charges to `step`: the formulation's reset penalty when the budget
        # counts it (the min-time formulation has one; the others never time out).
        self.timeout_charge = (getattr(env, "reset_penalty", 0)
                               if config.budget_counter == "step" else 0)
        self.counters = Counters()
        self.recent: deque[dict[str, Any]] = deque(maxlen=RECENT_EPISODES)
        self.obs: Any = None
        self._stop_signal: int | None = None

    # -- the run -----------------------------------------------------------------------------
    def train(self, resume_state: dict[str, Any] | None = None, resuming: bool = False) -> int:
        """Run to the step budget (or a stop signal). Returns the process exit status.

        The env is closed and the learner handle stopped at the end, however the run ends (a
        robot's driver stops it)."""
        try:
            self.learner.start(resume_state)
            if self.pacer is not None:
                self.pacer.begin(self.pacer.rate is not None or self.task_paced)
            try:
                return self._train(resume_state, resuming)
            finally:
                if self.pacer is not None:
                    self.pacer.end()
        finally:
            try:
                self.env.close()
            finally:
                self.learner.close()

    def _train(self, resume_state: dict[str, Any] | None, resuming: bool) -> int:
        from mintime.robots.device import RobotSafetyStop

        status = self.begin(resume_state, resuming)
        if status is not None:
            return status
        config, c = self.config, self.counters
        progress = ProgressBar(config.steps, c.step, self.quiet)
        ended: tuple[int, str] | None = None  # (exit status, message) of a stop mid-run

        def on_signal(signum: int) -> None:
            self._stop_signal = signum

        try:
            with stop_signals(on_signal):
                while c.step < config.steps and self._stop_signal is None:
                    try:
                        self.cycle()
                    except RobotSafetyStop as stop:  # the robot is stopped: save and end
                        ended = (SAFETY_STOP_STATUS,
                                 f"mintime train: {stop} at step {c.step:,}; checkpoint saved. "
                                 f"Once the robot is safe, continue with: mintime train "
                                 f"--resume {self.run.path}")
                        break
                    except LearnerLost as lost:
                        ended = (LEARNER_LOST_STATUS,
                                 f"mintime train: {lost}; stopped at step {c.step:,} "
                                 f"(--on-learner-loss stop); checkpoint saved, continue with: "
                                 f"mintime train --resume {self.run.path} --token ...")
                        break
                    self.duties()
                    if c.env_steps % 64 == 0:
                        progress.update(c.step, self.stats())
                progress.update(c.step, self.stats(), force=True)
        finally:
            progress.close()
        if ended is None and self._stop_signal is not None:
            name = signal.Signals(self._stop_signal).name
            ended = (0, f"{name}: stopped at step {c.step:,}; checkpoint saved. Continue with: "
                        f"mintime train --resume {self.run.path}")
        return self.finish(ended)

    def begin(self, resume_state: dict[str, Any] | None, resuming: bool) -> int | None:
        """Open the logs (restoring `resume_state`), take the first observation and set the
        schedule of the periodic duties. Returns an exit status when the run cannot start."""
        from mintime.robots.device import RobotSafetyStop

        if resume_state is not None:
            self._restore(resume_state)
            self._open_logs(resume_state["logs"])
        else:  # a new run, or one resumed before its first checkpoint: from step 0
            self._open_logs({} if resuming else None)
        try:
            if resume_state is None:
                self._apply_curriculum()
                self.obs, _ = self.env.reset()
            elif getattr(self.env.unwrapped, "needs_reset", False):
                # A robot (or a remote env) is where it is, not where the checkpoint was:
                # reset it, keeping the restored goal.
                self._apply_curriculum()
                self.obs, _ = self.env.reset(options={"keep_goal": True})
        except RobotSafetyStop as stop:  # nothing new happened: the last checkpoint stands
            self.close_logs()
            print(f"mintime train: {stop} before the first step; fix it, then start again "
                  f"(or --resume {self.run.path})", file=sys.stderr)
            return SAFETY_STOP_STATUS
        config, c = self.config, self.counters
        self._every = {"checkpoint": config.checkpoint_every, "save": config.save_every,
                       "log": config.log_every, "eval": config.eval_every or config.steps + 1}
        self._due = {name: (c.step // n + 1) * n for name, n in self._every.items()}
        self._session_start = (time.perf_counter(), c.env_steps, c.updates)
        self._wall_start = time.perf_counter() - c.wall_time
        return None

    def duties(self, checkpoints: bool = True) -> None:
        """After a cycle: the metrics row, evaluation, snapshot and checkpoint that fell due
        (`checkpoints=False`: the caller checkpoints, as a stack of seeds does together)."""
        c, every, due = self.counters, self._every, self._due
        if c.step >= due["log"]:
            self._log_metrics()
            due["log"] = (c.step // every["log"] + 1) * every["log"]
        if c.step >= due["eval"] and self.config.eval_every:
            self._evaluate()
            due["eval"] = (c.step // every["eval"] + 1) * every["eval"]
        if c.step >= due["save"]:
            self._save_snapshot()
            due["save"] = (c.step // every["save"] + 1) * every["save"]
        if checkpoints and c.step >= due["checkpoint"]:
            self.checkpoint()
            due["checkpoint"] = (c.step // every["checkpoint"] + 1) * every["checkpoint"]

    def finish(self, ended: tuple[int, str] | None = None) -> int:
        """End the run: stopped mid-run (`ended`: exit status and message), a checkpoint;
        complete, the last snapshot, a checkpoint, `summary.json` and the learning curve."""
        c, config = self.counters, self.config
        c.wall_time = time.perf_counter() - self._wall_start
        if ended is not None:
            self.checkpoint()
            self.close_logs()
            print(ended[1], file=sys.stderr)
            return ended[0]
        if self.run.snapshot_steps()[-1:] != [c.step]:
            self._save_snapshot()
        self.checkpoint()
        self.close_logs()
        self.learner.finish()  # (remote-local: the learner persists everything sent)
        self.run.write_json("summary.json", self.summary())
        from mintime.plots import learning_curve

        learning_curve(self.run.path / "episodes.csv", self.run.path / "learning_curve.png",
                       f"{config.env} ({config.formulation}), seed {config.seed}")
        return 0

    def stop_without_saving(self, summary: dict[str, Any]) -> None:
        """End the run here without a checkpoint (its last good one is kept): the logs closed
        and `summary.json` with `summary` added (a stacked seed that diverged)."""
        self.counters.wall_time = self._wall_time()
        self.close_logs()
        self.run.write_json("summary.json", {**self.summary(), **summary})

    # -- one control cycle -------------------------------------------------------------------
    def cycle(self) -> None:
        c, pacer = self.counters, self.pacer
        if pacer is not None:
            tick = pacer.next_tick()
        obs = self.obs
        action = self.learner.act(obs)
        if pacer is not None:
            latency = time.perf_counter() - tick.actual  # observation in hand -> action sent
        reward_sum, env_steps_before = 0.0, c.env_steps
        for _ in range(self.config.action_repeat):
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            reward_sum += float(reward)
            c.env_steps += 1
            c.step += 1
            if info.get("timeout"):
                c.step += self.timeout_charge
            episode = info.get("task_episode")
            if episode is not None:
                self._log_episode(episode)
            if terminated or truncated:
                break
        # One transition per cycle: the first observation, the action, the summed reward, the
        # last observation and its `terminated`. At a timeout next_obs is the observation
        # reached *before* the reset, and the transition is not terminal: the learner
        # bootstraps from it.
        self.learner.observe(obs, action, reward_sum, next_obs, terminated,
                             env_steps_before, c.env_steps, c.step)
        if terminated or truncated:
            self._apply_curriculum()
            self.obs = self.env.reset()[0]
        else:
            self.obs = next_obs
        if pacer is not None:
            pacer.record(tick, latency, c.step)
            self.timing_log.write({"step": c.step, "scheduled": tick.scheduled,
                                   "actual": tick.actual, "latency": latency})
        self.learner.after_cycle(c.step)  # (after the action went out: new weights, health)
        c.updates = self.learner.updates

    def _apply_curriculum(self) -> None:
        """The curriculum's value at this step, for the goals drawn from the next reset on."""
        if self.curriculum is not None:
            self.goal_parameter = self.curriculum.apply(self.env, self.counters.step)

    # -- state -------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        learner = self.learner.state()  # first: a learner elsewhere reports its updates
        self.counters.updates = self.learner.updates
        logs = {"episodes": self.episodes_log.offset(), "metrics": self.metrics_log.offset()}
        if self.eval_log:
            logs["eval"] = self.eval_log.offset()
        if self.pacer is not None:
            logs["timing"] = self.timing_log.offset()
        return {"counters": asdict(self.counters), "env": self.env.get_state(),
                "obs": self.obs, "recent": list(self.recent),
                "goal_parameter": self.goal_parameter, "logs": logs, **learner}

    def _restore(self, state: dict[str, Any]) -> None:
        self.counters = Counters(**state["counters"])
        self.env.set_state(state["env"])
        self.obs = state["obs"]
        self.recent.extend(state["recent"])
        self.goal_parameter = state.get("goal_parameter")

    def checkpoint(self) -> None:
        if not self.learner.persists:
            return
        self.counters.wall_time = self._wall_time()
        self.tensorboard.flush()
        self.run.save_checkpoint(self.counters.step, self._state())

    def _save_snapshot(self) -> None:
        if self.learner.persists:
            self.run.save_snapshot(self.counters.step,
                                   self.learner.snapshot(self.counters.env_steps))

    # -- logs --------------------------------------------------------------------------------
    def _open_logs(self, offsets: dict[str, int] | None) -> None:
        """New logs (`offsets` None), or existing ones cut back to `offsets` bytes (a resume;
        missing entries cut back to the header)."""
        def cut(name: str) -> int | None:
            return None if offsets is None else offsets.get(name, 0)

        self.episodes_log = self.run.csv("episodes.csv", EPISODE_COLUMNS, cut("episodes"))
        self.metrics_log = self.run.csv("metrics.csv", METRIC_COLUMNS, cut("metrics"))
        self.eval_log = None
        if self.config.eval_every:
            from mintime.evaluate import EVAL_COLUMNS

            self.eval_log = self.run.csv("eval.csv", EVAL_COLUMNS, cut("eval"))
        if self.pacer is not None:
            self.timing_log = self.run.csv("timing.csv", TIMING_COLUMNS, cut("timing"))
        from torch.utils.tensorboard import SummaryWriter

        self.tensorboard = SummaryWriter(
            str(self.run.path / "tb"), purge_step=None if offsets is None else self.counters.step)

    def close_logs(self) -> None:
        self.episodes_log.close()
        self.metrics_log.close()
        if self.eval_log:
            self.eval_log.close()
        if self.pacer is not None:
            self.timing_log.close()
        self.tensorboard.close()

    def _wall_time(self) -> float:
        return time.perf_counter() - self._wall_start

    def _log_episode(self, episode: dict[str, Any]) -> None:
        c = self.counters
        c.episodes += 1
        success = (episode["timeouts"] == 0 if "timeouts" in episode
                   else episode["steps_to_goal"] is not None)
        self.recent.append({"return": episode["return"], "success": success,
                            "timeouts": episode.get("timeouts", 0)})
        self.episodes_log.write({
            "step": c.step, "env_steps": c.env_steps, "episode": c.episodes,
            "return": episode["return"], "length": episode["length"],
            "timeouts": episode.get("timeouts", 0), "wall_time": self._wall_time(),
            "steps_to_goal": episode.get("steps_to_goal"),
            "steps_on_goal": episode.get("steps_on_goal"),
        })

    def _log_metrics(self) -> None:
        c = self.counters
        metrics = self.learner.metrics()  # (first: it brings the updates up to date)
        c.updates = self.learner.updates
        stats = self.stats()
        row: dict[str, Any] = {"step": c.step, "env_steps": c.env_steps, "updates": c.updates,
                               "episodes": c.episodes, "return_recent": stats["return_mean"],
                               "steps_per_second": stats["steps_per_second"],
                               "updates_per_second": stats["updates_per_second"],
                               "wall_time": self._wall_time(),
                               "goal_parameter": self.goal_parameter, **metrics}
        self.metrics_log.write(row)
        for key, value in row.items():
            if key not in ("step", "wall_time") and value is not None:
                self.tensorboard.add_scalar(f"train/{key}", value, c.step)

    def _evaluate(self) -> None:
        """Score the current policy on every formulation of the task (`eval.csv`). Acting
        deterministically draws no random numbers, so training goes on exactly as without."""
        from mintime.evaluate import cross_evaluate, run_limits

        config, step = self.config, self.counters.step
        scores = cross_evaluate(self.learner.agent, config.env, config.env_kwargs,
                                config.eval_episodes, seeds(config.seed)["eval"],
                                threads=config.threads or 1, **run_limits(config))
        for score in scores:
            row = score.row(step)
            self.eval_log.write(row)
            self.tensorboard.add_scalar(f"eval/{score.formulation}_return", row["return_mean"],
                                        step)

    # -- statistics --------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Recent return and success rate, and this session's throughput."""
        c = self.counters
        start, env0, updates0 = self._session_start
        elapsed = max(time.perf_counter() - start, 1e-9)
        recent = list(self.recent)
        return {
            "episodes": c.episodes,
            "return_mean": float(np.mean([e["return"] for e in recent])) if recent else None,
            "success_rate": success_rate(recent),
            "steps_per_second": (c.env_steps - env0) / elapsed,
            "updates_per_second": (c.updates - updates0) / elapsed,
        }

    def summary(self) -> dict[str, Any]:
        """`summary.json`: the counters and recent results, the timing with a pacer, and what
        the learner handle adds (the async and remote modes' transport counts)."""
        c, config = self.counters, self.config
        recent = list(self.recent)
        out: dict[str, Any] = {
            "env": config.env, "formulation": config.formulation, "seed": config.seed,
            **asdict(c), "budget_counter": config.budget_counter,
            "steps_per_second": c.env_steps / c.wall_time if c.wall_time else None,
            "final_return_mean": (float(np.mean([e["return"] for e in recent]))
                                  if recent else None),
            "success_rate": success_rate(recent),
            "recent_episodes": len(recent),
        }
        if config.formulation == "min-time":
            out["time_limit"] = config.time_limit
            out["reset_penalty"] = config.reset_penalty
            out["open_episode"] = self.env.get_state()["formulation"]["episode"]
        if self.pacer is not None:
            out["mode"] = config.mode
            out["realtime"] = config.realtime
            out["action_repeat"] = config.action_repeat
            out["timing"] = self.pacer.summary()
            if self.task_paced:  # the task's own clock counted its late command cycles
                out["timing"]["task_overruns"] = int(self.env.unwrapped.overruns)
        out.update(self.learner.summary())
        return out


def success_rate(recent: list[dict[str, Any]]) -> float | None:
    """Min-time: the share of recent sub-episodes that reached the goal before the time
    limit; guiding / contact: the share of recent episodes that reached the goal."""
    if not recent:
        return None
    if all("timeouts" in e for e in recent) and any(e["timeouts"] for e in recent):
        return len(recent) / (len(recent) + sum(e["timeouts"] for e in recent))
    return float(np.mean([e["success"] for e in recent]))
