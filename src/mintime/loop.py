"""The synchronous training loop: the only place an env meets an agent.

Each iteration: act, step the env, store the transition, update on schedule, log, reset when
the episode ended. Two counters (issue "SAC ... mintime train"):

- `env_steps` counts transitions; `--warmup` and `--update-every` count these.
- `step` counts env steps plus the reset penalty charged at each timeout (a reset costs real
  time; the paper's simulation code charged its step budget this way). `--steps`,
  `--save-every`, `--checkpoint-every` and `--log-every` count these.

A checkpoint captures everything (agent, optimizers, replay buffer, every RNG, env state,
counters, the observation in hand, how much of each log was written), so a run killed at any
moment and resumed writes the same `episodes.csv` as an uninterrupted run, bar `wall_time`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

import mintime
from mintime.agents.sac import SAC
from mintime.config import TrainConfig
from mintime.curriculum import parse_curriculum
from mintime.errors import TrainingDiverged, UserError
from mintime.evaluate import EVAL_COLUMNS, cross_evaluate, run_limits
from mintime.plots import learning_curve
from mintime.progress import ProgressBar
from mintime.replay import ReplayBuffer
from mintime.rundir import RunDir

EPISODE_COLUMNS = ("step", "env_steps", "episode", "return", "length", "timeouts", "wall_time",
                   "steps_to_goal", "steps_on_goal")
METRIC_KEYS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")
METRIC_COLUMNS = ("step", "env_steps", "updates", "episodes", *METRIC_KEYS,
                  "return_recent", "steps_per_second", "updates_per_second", "wall_time",
                  "goal_parameter")
#: Episodes in the "recent" window of the progress bar, metrics and the summary.
RECENT_EPISODES = 20
#: Exit status of a run a robot's safety stop ended (the checkpoint before it is kept).
SAFETY_STOP_STATUS = 4


def make_learner(config: TrainConfig, env: Any, seed: dict[str, int], device: torch.device
                 ) -> tuple[Any, Any]:
    """The agent and replay buffer for the env's observations: SAC and a flat buffer for a
    vector, PixelSAC (Appendix A.2) and a frame buffer for a `pixels` + `proprio` dict."""
    import gymnasium as gym

    space = env.observation_space
    act_dim = int(np.prod(env.action_space.shape))
    if isinstance(space, gym.spaces.Dict):
        from mintime.agents.pixel_sac import PixelSAC
        from mintime.replay import PixelReplayBuffer

        proprio = int(np.prod(space["proprio"].shape)) if "proprio" in space.spaces else 0
        # Robot-style tasks observe their previous action; the networks then take it in too.
        sac_config = dataclasses.replace(config.pixel_sac_config(),
                                         previous_action="prev_action" in space.spaces)
        agent = PixelSAC(space["pixels"].shape, proprio, act_dim, sac_config,
                         seed=seed["agent"], device=device)
        buffer = PixelReplayBuffer(config.buffer_size, space, env.action_space,
                                   seed=seed["buffer"], device=device)
        return agent, buffer
    agent = SAC(int(np.prod(space.shape)), act_dim, config.sac_config(), seed=seed["agent"],
                device=device)
    buffer = ReplayBuffer(space.shape, act_dim, config.buffer_size, seed=seed["buffer"],
                          device=device)
    return agent, buffer


@dataclass
class Counters:
    step: int = 0
    env_steps: int = 0
    episodes: int = 0
    updates: int = 0
    wall_time: float = 0.0  # seconds of training, summed over resumes


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {name}: CUDA is not available on this machine")
    return torch.device(name)


def seeds(seed: int) -> dict[str, int]:
    """Independent seeds for the env, the agent, the replay buffer and the evaluation
    episodes, from the run's one."""
    env, agent, buffer, evaluation = np.random.SeedSequence(seed).generate_state(4)
    return {"env": int(env), "agent": int(agent), "buffer": int(buffer),
            "eval": int(evaluation)}


class Trainer:
    #: Whether this process's buffer is the one learned from (async and remote learners
    #: keep their own: here it is a placeholder of one transition).
    keeps_buffer = True

    def __init__(self, config: TrainConfig, run: RunDir, quiet: bool = False,
                 token: str | None = None) -> None:
        self.config = config
        self.run = run
        self.quiet = quiet
        self.token = token  # the remote modes' shared secret (never written to the run)
        # Subnormal floats (Adam moments of dead ReLU units) slow CPU matmuls up to 1.7x after
        # a few hundred updates; flush them. Set before any parallel op so the worker threads
        # inherit it.
        torch.set_flush_denormal(True)
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        self.device = resolve_device(config.device)
        seed = seeds(config.seed)
        self.env = self._make_env(seed["env"])
        self.agent, self.buffer = make_learner(
            config if self.keeps_buffer else config.replace(buffer_size=1), self.env, seed,
            self.device)
        self.curriculum = (parse_curriculum(config.curriculum) if config.curriculum
                           else None)
        self.goal_parameter: float | None = None
        self.reset_penalty = getattr(self.env, "reset_penalty", 0)
        self.counters = Counters()
        self.recent: deque[dict[str, Any]] = deque(maxlen=RECENT_EPISODES)
        self._metric_sum = torch.zeros(len(METRIC_KEYS), device=self.device)
        self._metric_count = 0
        self._stop_signal: int | None = None

    def _make_env(self, seed: int) -> Any:
        return mintime.make(self.config.env, formulation=self.config.formulation, seed=seed,
                            **self.config.env_options())

    # -- state ------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        return {
            "counters": asdict(self.counters),
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "env": self.env.get_state(),
            "obs": self.obs,
            "recent": list(self.recent),
            "goal_parameter": self.goal_parameter,
            "metric_sum": self._metric_sum.cpu(),
            "metric_count": self._metric_count,
            "torch_rng": torch.get_rng_state(),
            "logs": {"episodes": self.episodes_log.offset(), "metrics": self.metrics_log.offset(),
                     **({"eval": self.eval_log.offset()} if self.eval_log else {})},
        }

    def _restore(self, state: dict[str, Any]) -> None:
        self.counters = Counters(**state["counters"])
        self.agent.load_state_dict(state["agent"])
        if self.keeps_buffer:  # (else the buffer is the learner's: it restores its own)
            self.buffer.load_state_dict(state["buffer"])
        self.env.set_state(state["env"])
        self.obs = state["obs"]
        self.recent.extend(state["recent"])
        self.goal_parameter = state.get("goal_parameter")
        self._metric_sum = state["metric_sum"].to(self.device)
        self._metric_count = state["metric_count"]
        torch.set_rng_state(state["torch_rng"])

    def _open_logs(self, offsets: dict[str, int] | None) -> None:
        """New logs (`offsets` None), or existing ones cut back to `offsets` bytes (a resume;
        missing entries cut back to the header)."""
        def cut(name: str) -> int | None:
            return None if offsets is None else offsets.get(name, 0)

        self.episodes_log = self.run.csv("episodes.csv", EPISODE_COLUMNS, cut("episodes"))
        self.metrics_log = self.run.csv("metrics.csv", METRIC_COLUMNS, cut("metrics"))
        self.eval_log = (self.run.csv("eval.csv", EVAL_COLUMNS, cut("eval"))
                         if self.config.eval_every else None)
        from torch.utils.tensorboard import SummaryWriter

        self.tensorboard = SummaryWriter(
            str(self.run.path / "tb"), purge_step=None if offsets is None else self.counters.step)

    # -- the loop ---------------------------------------------------------------------------
    def train(self, resume_state: dict[str, Any] | None = None, resuming: bool = False) -> int:
        """Run to the step budget (or a stop signal). Returns the process exit status.

        The env is closed at the end, however the run ends (a robot's driver stops it)."""
        try:
            return self._train(resume_state, resuming)
        finally:
            self.env.close()

    def _train(self, resume_state: dict[str, Any] | None, resuming: bool) -> int:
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
            self._close_logs()
            print(f"mintime train: {stop} before the first step; fix it, then start again "
                  f"(or --resume {self.run.path})", file=sys.stderr)
            return SAFETY_STOP_STATUS
        config, c = self.config, self.counters
        every = {"checkpoint": config.checkpoint_every, "save": config.save_every,
                 "log": config.log_every, "eval": config.eval_every or config.steps + 1}
        due = {name: (c.step // n + 1) * n for name, n in every.items()}
        self._session_start = (time.perf_counter(), c.env_steps, c.updates)
        self._wall_start = time.perf_counter() - c.wall_time
        progress = ProgressBar(config.steps, c.step, self.quiet)
        previous_handlers = self._install_signal_handlers()
        safety_stop: RobotSafetyStop | None = None
        try:
            while c.step < config.steps and self._stop_signal is None:
                try:
                    self._iteration()
                except RobotSafetyStop as stop:  # the robot is stopped: save and end
                    safety_stop = stop
                    break
                if c.step >= due["log"]:
                    self._log_metrics()
                    due["log"] = (c.step // every["log"] + 1) * every["log"]
                if c.step >= due["eval"] and config.eval_every:
                    self._evaluate()
                    due["eval"] = (c.step // every["eval"] + 1) * every["eval"]
                if c.step >= due["save"]:
                    self._save_snapshot()
                    due["save"] = (c.step // every["save"] + 1) * every["save"]
                if c.step >= due["checkpoint"]:
                    self._checkpoint()
                    due["checkpoint"] = (c.step // every["checkpoint"] + 1) * every["checkpoint"]
                if c.env_steps % 64 == 0:
                    progress.update(c.step, self.stats())
            progress.update(c.step, self.stats(), force=True)
        finally:
            progress.close()
            self._restore_signal_handlers(previous_handlers)
        c.wall_time = time.perf_counter() - self._wall_start
        if safety_stop is not None:
            self._checkpoint()
            self._close_logs()
            print(f"mintime train: {safety_stop} at step {c.step:,}; checkpoint saved. Once "
                  f"the robot is safe, continue with: mintime train --resume {self.run.path}",
                  file=sys.stderr)
            return SAFETY_STOP_STATUS
        if self._stop_signal is not None:
            self._checkpoint()
            self._close_logs()
            name = signal.Signals(self._stop_signal).name
            print(f"{name}: stopped at step {c.step:,}; checkpoint saved. Continue with: "
                  f"mintime train --resume {self.run.path}", file=sys.stderr)
            return 0
        if self.run.snapshot_steps()[-1:] != [c.step]:
            self._save_snapshot()
        self._checkpoint()
        self._close_logs()
        summary = self.summary()
        self.run.write_json("summary.json", summary)
        learning_curve(self.run.path / "episodes.csv", self.run.path / "learning_curve.png",
                       f"{config.env} ({config.formulation}), seed {config.seed}")
        return 0

    def _iteration(self) -> None:
        config, c = self.config, self.counters
        action = self.agent.act(self.obs)
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        # At a timeout next_obs is the observation reached *before* the reset, and the
        # transition is not terminal: the learner bootstraps from it.
        self.buffer.add(self.obs, action, reward, next_obs, terminated)
        c.env_steps += 1
        c.step += 1
        if info.get("timeout"):
            c.step += self.reset_penalty
        if (c.env_steps >= config.warmup and c.env_steps % config.update_every == 0
                and len(self.buffer) >= config.batch_size):
            self._update()
        episode = info.get("task_episode")
        if episode is not None:
            self._log_episode(episode)
        if terminated or truncated:
            self._apply_curriculum()
            self.obs = self.env.reset()[0]
        else:
            self.obs = next_obs

    def _apply_curriculum(self) -> None:
        """The curriculum's value at this step, for the goals drawn from the next reset on."""
        if self.curriculum is not None:
            self.goal_parameter = self.curriculum.apply(self.env, self.counters.step)

    def _update(self) -> None:
        metrics = self.agent.update(self.buffer.sample(self.config.batch_size))
        values = torch.stack([metrics[k] for k in METRIC_KEYS])
        self.counters.updates += 1
        if not bool(torch.isfinite(values).all()):
            bad = [k for k, v in zip(METRIC_KEYS, values.tolist(), strict=True)
                   if not np.isfinite(v)]
            raise TrainingDiverged(
                f"non-finite {', '.join(bad)} at step {self.counters.step:,} (update "
                f"{self.counters.updates:,}); stopped without saving, the last good "
                f"checkpoint in {self.run.checkpoints} is kept"
            )
        self._metric_sum += values
        self._metric_count += 1

    # -- logging ----------------------------------------------------------------------------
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

    def stats(self) -> dict[str, Any]:
        """Recent return and success rate, and this session's throughput."""
        c = self.counters
        start, env0, updates0 = self._session_start
        elapsed = max(time.perf_counter() - start, 1e-9)
        recent = list(self.recent)
        return {
            "episodes": c.episodes,
            "return_mean": float(np.mean([e["return"] for e in recent])) if recent else None,
            "success_rate": self._success_rate(recent),
            "steps_per_second": (c.env_steps - env0) / elapsed,
            "updates_per_second": (c.updates - updates0) / elapsed,
        }

    @staticmethod
    def _success_rate(recent: list[dict[str, Any]]) -> float | None:
        """Min-time: the share of recent sub-episodes that reached the goal before the time
        limit; guiding / contact: the share of recent episodes that reached the goal."""
        if not recent:
            return None
        if all("timeouts" in e for e in recent) and any(e["timeouts"] for e in recent):
            return len(recent) / (len(recent) + sum(e["timeouts"] for e in recent))
        return float(np.mean([e["success"] for e in recent]))

    def _log_metrics(self) -> None:
        c = self.counters
        stats = self.stats()
        row: dict[str, Any] = {"step": c.step, "env_steps": c.env_steps, "updates": c.updates,
                               "episodes": c.episodes, "return_recent": stats["return_mean"],
                               "steps_per_second": stats["steps_per_second"],
                               "updates_per_second": stats["updates_per_second"],
                               "wall_time": self._wall_time(),
                               "goal_parameter": self.goal_parameter}
        if self._metric_count:
            means = (self._metric_sum / self._metric_count).tolist()
            row.update(zip(METRIC_KEYS, means, strict=True))
            self._metric_sum.zero_()
            self._metric_count = 0
        self.metrics_log.write(row)
        for key, value in row.items():
            if key not in ("step", "wall_time") and value is not None:
                self.tensorboard.add_scalar(f"train/{key}", value, c.step)

    def _evaluate(self) -> None:
        """Score the current policy on every formulation of the task (`eval.csv`). Acting
        deterministically draws no random numbers, so training goes on exactly as without."""
        config, step = self.config, self.counters.step
        scores = cross_evaluate(self.agent, config.env, config.env_kwargs,
                                config.eval_episodes, seeds(config.seed)["eval"],
                                threads=config.threads or 1, **run_limits(config))
        for score in scores:
            row = score.row(step)
            self.eval_log.write(row)
            self.tensorboard.add_scalar(f"eval/{score.formulation}_return", row["return_mean"],
                                        step)

    def _save_snapshot(self) -> None:
        c = self.counters
        self.run.save_snapshot(c.step, {"env_steps": c.env_steps,
                                        "agent": type(self.agent).__name__,
                                        "policy": self.agent.policy_state_dict(),
                                        "config": self.config.to_dict()})

    def _checkpoint(self) -> None:
        self.counters.wall_time = self._wall_time()
        self.tensorboard.flush()
        self.run.save_checkpoint(self.counters.step, self._state())

    def _close_logs(self) -> None:
        self.episodes_log.close()
        self.metrics_log.close()
        if self.eval_log:
            self.eval_log.close()
        self.tensorboard.close()

    def summary(self) -> dict[str, Any]:
        c, config = self.counters, self.config
        recent = list(self.recent)
        out: dict[str, Any] = {
            "env": config.env, "formulation": config.formulation, "seed": config.seed,
            **asdict(c),
            "steps_per_second": c.env_steps / c.wall_time if c.wall_time else None,
            "final_return_mean": (float(np.mean([e["return"] for e in recent]))
                                  if recent else None),
            "success_rate": self._success_rate(recent),
            "recent_episodes": len(recent),
        }
        if config.formulation == "min-time":
            out["time_limit"] = config.time_limit
            out["reset_penalty"] = config.reset_penalty
            out["open_episode"] = self.env.get_state()["formulation"]["episode"]
        return out

    # -- signals ----------------------------------------------------------------------------
    def _install_signal_handlers(self) -> dict[int, Any]:
        def stop(signum: int, frame: Any) -> None:
            del frame
            self._stop_signal = signum

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread: no handlers
                previous[sig] = signal.signal(sig, stop)
        return previous

    @staticmethod
    def _restore_signal_handlers(previous: dict[int, Any]) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def check_task(config: TrainConfig) -> None:
    """Raise ValueError now if the run's task cannot be built (before any file is written)."""
    options = config.env_options()
    if options.get("time_limit") == "auto":
        options["time_limit"] = 1
    if config.mode == "remote":  # the env is on the env server: check the names only
        from mintime.envs.registry import split_options

        split_options(config.env, config.formulation, options)
        return
    env = mintime.make(config.env, formulation=config.formulation, **options)
    # The networks must fit the observations (a pixel encoder needs a large enough image).
    make_learner(config.replace(buffer_size=min(config.buffer_size, 1000)), env, seeds(0),
                 torch.device("cpu"))
    if config.curriculum:
        curriculum = parse_curriculum(config.curriculum)
        curriculum.apply(env, 0)  # a UserError if the env has no such goal parameter
        curriculum.apply(env, curriculum.steps)
    from mintime.async_loop import check_mode

    check_mode(config, env)  # what --mode async / eval cannot do with this task
    env.close()


def choose_time_limit(config: TrainConfig, run: RunDir) -> TrainConfig:
    """--time-limit auto: the initial-policy target-hit diagnostic picks the time limit.

    The diagnostic (Sec. 5) goes to `hits/` in the run directory; the chosen time limit and
    the recommendation go into the config, so `config.yaml` repeats the run without it.
    """
    if config.formulation != "min-time" or config.time_limit != "auto":
        return config
    from mintime import hits

    seeds = list(range(config.seed, config.seed + config.hits_seeds))
    result = hits.count_hits(config.env, config.hits_time_limits, seeds,
                             steps=config.hits_steps, reset_penalty=config.reset_penalty,
                             policy="squashed", env_kwargs=config.env_kwargs)
    recommendation = hits.recommend(result, threshold=config.hits_threshold)
    hits.write_outputs(result, recommendation, run.path / "hits")
    print(f"--time-limit auto: {recommendation.message}", file=sys.stderr)
    config = config.replace(time_limit=recommendation.time_limit, auto_time_limit={
        "time_limit": recommendation.time_limit,
        "mean_hits": recommendation.mean_hits,
        "threshold": recommendation.threshold,
        "meets_threshold": recommendation.meets_threshold,
        "seeds": seeds, "steps": config.hits_steps, "policy": "squashed",
        "details": "hits/hits.csv",
    })
    run.write_config(config)
    return config


def train(config: TrainConfig, run_dir: str | Path, quiet: bool = False,
          token: str | None = None) -> int:
    """Start a new run in `run_dir` (refused if it exists)."""
    run = RunDir.create(run_dir, config)
    config = choose_time_limit(config, run)
    return _trainer_class(config)(config, run, quiet, token).train()


def resume(run_dir: str | Path, steps: int | None = None, quiet: bool = False,
           token: str | None = None) -> int:
    """Continue the run in `run_dir` from its newest valid checkpoint (`steps`: a new budget)."""
    run = RunDir.open(run_dir)
    config = run.config()
    if steps is not None:
        config = config.replace(steps=steps)
        run.write_config(config)
    state = run.load_checkpoint()
    config = choose_time_limit(config, run)  # a run stopped during its diagnostic
    if state is None:
        print(f"warning: {run.path} has no checkpoint; starting it again from step 0",
              file=sys.stderr)
    return _trainer_class(config)(config, run, quiet, token).train(state, resuming=True)


def _trainer_class(config: TrainConfig) -> type[Trainer]:
    """Trainer itself, or the real-time / async / eval loop built on it (async_loop.py)."""
    from mintime.async_loop import trainer_class

    return trainer_class(config)
