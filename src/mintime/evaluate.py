"""Evaluation of trained policies: steps to goal and steps on goal (the paper's Sec. 4), and
returns on every formulation of the task (the cross-formulation evaluation).

Steps to goal / steps on goal: the deterministic (mean) policy runs fixed-length episodes that
do not end at the goal. Per episode, `steps_to_goal` is the number of steps taken when the goal
test first held (an episode that never gets there is counted and reported, never hidden) and
`steps_on_goal` the number of steps at which it held. The goal test is the env's in-target test
(the guiding and contact formulations' goal: no velocity condition), with the run's
`env_kwargs` and any given here on top, so policies of every formulation are judged alike.

Cross-formulation scores (`mintime train --eval-every`, `mintime evaluate --formulation`): the
same policy on the guiding and the contact task (returns over 1000 steps) and on the
minimum-time task (the run's time limit and reset penalty where it has them, else 1000 and 20;
an episode is cut at 5,000 env steps and then counts as a failure, with the return it had).

Episodes are stepped as one batch (`mintime.envs.batched`: MuJoCo's batched physics for the
dm_control tasks), with one batched actor forward per step, so the paper's size (500 episodes x
5000 steps per policy) takes seconds to minutes, not hours.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mintime.accounting import MinimumTimeAccount
from mintime.envs.batched import put, take
from mintime.errors import UserError
from mintime.values import parse_integer

EVALUATION_COLUMNS = ("snapshot_step", "episode", "steps_to_goal", "steps_on_goal")
EVAL_COLUMNS = ("step", "formulation", "return_mean", "return_ci_low", "return_ci_high",
                "steps_to_goal_mean", "steps_on_goal_mean", "episodes", "reached")
SCORED_FORMULATIONS = ("guiding", "contact", "min-time")
#: The cross-formulation evaluation's protocol (issue 5): guiding and contact returns over
#: 1000 steps (Table 1's episode length); the minimum-time task with these when the run has no
#: time limit of its own (the paper's simulation code's penalty), each episode cut at 5,000.
FIXED_EPISODE_STEPS = 1000
DEFAULT_TIME_LIMIT = 1000
DEFAULT_RESET_PENALTY = 20
MIN_TIME_STEP_CAP = 5000


class Policy(Protocol):
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray: ...


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The env seed of each evaluation episode."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(episodes)]


def goal_metrics(in_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """From an (episodes, steps) boolean matrix of goal tests: steps to goal (NaN if never)
    and steps on goal, per episode."""
    in_goal = np.asarray(in_goal, dtype=bool)
    reached = in_goal.any(axis=1)
    first = np.argmax(in_goal, axis=1) + 1
    return np.where(reached, first, np.nan), in_goal.sum(axis=1)


def fixed_length_rollout(policy: Policy, batch: Any, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Every lane of `batch` from a new episode for `steps` steps: the goal test and the goal
    distance at every step, (lanes, steps) each."""
    lanes = np.arange(batch.n)
    obs = batch.reset(lanes, keep_goal=False)
    flags = np.zeros((batch.n, steps), dtype=bool)
    distances = np.zeros((batch.n, steps))
    for t in range(steps):
        obs, flags[:, t], distances[:, t] = batch.step(policy.act(obs, deterministic=True),
                                                       lanes)
    return flags, distances


def goal_flags(policy: Policy, env_id: str, env_options: dict[str, Any], episodes: int,
               episode_steps: int, seed: int = 0, threads: int = 1) -> np.ndarray:
    """Run `episodes` fixed-length episodes side by side; the goal test at every step."""
    from mintime.registry import make_batch

    batch = make_batch(env_id, env_options, episode_seeds(seed, episodes), threads)
    try:
        return fixed_length_rollout(policy, batch, episode_steps)[0]
    finally:
        batch.close()


@dataclass
class MinimumTimeEpisodes:
    """Task episodes of the minimum-time formulation, one per lane (arrays over lanes)."""

    returns: np.ndarray
    env_steps: np.ndarray
    timeouts: np.ndarray
    reached: np.ndarray  # the goal before the cap


def minimum_time_rollout(policy: Policy, batch: Any, time_limit: int, reset_penalty: int,
                         cap: int = MIN_TIME_STEP_CAP) -> MinimumTimeEpisodes:
    """One minimum-time task episode per lane, as `mintime.formulations.MinimumTime` runs it
    (the same accounting, `mintime.accounting.MinimumTimeAccount`): -1 per step, a
    goal-keeping reset and `reset_penalty` steps charged at each timeout, the end at the goal;
    or the cap, `cap` env steps, after which the episode counts as failed with the return it
    had."""
    n = batch.n
    account = MinimumTimeAccount(time_limit, reset_penalty, lanes=n)
    obs = batch.reset(np.arange(n), keep_goal=False)
    reached = np.zeros(n, dtype=bool)
    live = np.arange(n)
    while live.size:
        new_obs, hit, _ = batch.step(policy.act(take(obs, live), deterministic=True), live)
        put(obs, live, new_obs)
        _, timed_out = account.record(hit, live)
        reached[live] = hit
        over = account.env_steps[live] >= cap
        restart = live[timed_out & ~over]
        if restart.size:
            put(obs, restart, batch.reset(restart, keep_goal=True))
            account.reset(restart, keep_goal=True)
        live = live[~hit & ~over]
    return MinimumTimeEpisodes(account.returns, account.env_steps.copy(),
                               account.timeouts.copy(), reached)


@dataclass
class Score:
    """A policy's episodes on one formulation of its task."""

    formulation: str
    returns: np.ndarray
    steps_to_goal: np.ndarray  # NaN where an episode never reached the goal
    steps_on_goal: np.ndarray | None  # None for min-time: its episode ends at the goal

    def row(self, step: int) -> dict[str, Any]:
        from mintime.stats import mean_ci95

        mean, low, high = mean_ci95(self.returns)
        reached = ~np.isnan(self.steps_to_goal)
        return {
            "step": step, "formulation": self.formulation, "return_mean": float(mean),
            "return_ci_low": _finite_or_none(low), "return_ci_high": _finite_or_none(high),
            "steps_to_goal_mean": (float(self.steps_to_goal[reached].mean())
                                   if reached.any() else None),
            "steps_on_goal_mean": (None if self.steps_on_goal is None
                                   else float(self.steps_on_goal.mean())),
            "episodes": len(self.returns), "reached": int(reached.sum()),
        }


def scoring_options(env_id: str, formulation: str, run_env_kwargs: dict[str, Any]
                    ) -> dict[str, Any]:
    """The env options of `formulation`'s task: its defaults, then the run's env options."""
    from mintime.registry import get_spec

    options = {**get_spec(env_id).defaults_for(formulation), **run_env_kwargs}
    options.pop("render_mode", None)
    return options


def cross_evaluate(policy: Policy, env_id: str, env_kwargs: dict[str, Any], episodes: int,
                   seed: int, formulations: tuple[str, ...] = SCORED_FORMULATIONS,
                   time_limit: int = DEFAULT_TIME_LIMIT,
                   reset_penalty: int = DEFAULT_RESET_PENALTY, threads: int = 1) -> list[Score]:
    """Score the deterministic policy on each formulation of the task, over the same
    `episodes` episode seeds. Guiding and contact share a rollout when their env options
    agree (their rewards are functions of the same goal test and distance)."""
    from mintime.formulations import FORMULATIONS
    from mintime.registry import make_batch

    seeds = episode_seeds(seed, episodes)
    scores: dict[str, Score] = {}
    rollouts: list[tuple[dict[str, Any], tuple[np.ndarray, np.ndarray]]] = []
    for name in formulations:
        options = scoring_options(env_id, name, env_kwargs)
        batch = None
        try:
            if name == "min-time":
                batch = make_batch(env_id, options, seeds, threads)
                m = minimum_time_rollout(policy, batch, time_limit, reset_penalty)
                to_goal = np.where(m.reached, m.env_steps, np.nan)
                scores[name] = Score(name, m.returns, to_goal, None)
                continue
            done = [r for o, r in rollouts if o == options]
            if done:
                flags, distances = done[0]
            else:
                batch = make_batch(env_id, options, seeds, threads)
                flags, distances = fixed_length_rollout(policy, batch, FIXED_EPISODE_STEPS)
                rollouts.append((options, (flags, distances)))
        finally:
            if batch is not None:
                batch.close()
        rewards = FORMULATIONS[name].reward({"goal_reached": flags, "goal_distance": distances})
        to_goal, on_goal = goal_metrics(flags)
        scores[name] = Score(name, rewards.sum(axis=1), to_goal, on_goal)
    return [scores[name] for name in formulations]


def run_limits(config: Any) -> dict[str, int]:
    """The minimum-time scoring's time limit and reset penalty for a run: its own when it is
    a minimum-time run, else the defaults."""
    if config.formulation == "min-time" and isinstance(config.time_limit, int):
        return {"time_limit": config.time_limit, "reset_penalty": config.reset_penalty}
    return {"time_limit": DEFAULT_TIME_LIMIT, "reset_penalty": DEFAULT_RESET_PENALTY}


def evaluation_env_options(env_id: str, run_env_kwargs: dict[str, Any],
                           extra: dict[str, Any]) -> dict[str, Any]:
    """The in-target goal test (contact formulation's defaults) plus the run's options."""
    return {**scoring_options(env_id, "contact", run_env_kwargs), **extra}


def _finite_or_none(value: Any) -> float | None:
    return float(value) if np.isfinite(value) else None


# -- the command ------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="a training run directory")
    parser.add_argument("--snapshot", default="latest", help="latest or a step in snapshots/")
    parser.add_argument("--all-snapshots", action="store_true",
                        help="every snapshot in snapshots/ instead of one")
    parser.add_argument("--formulation", choices=(*SCORED_FORMULATIONS, "all"),
                        help="score returns on this formulation's task (or all three) into "
                        "eval.csv, instead of steps to goal / on goal into evaluation.csv")
    parser.add_argument("--episodes", help="episodes per policy (default: 500; with "
                        "--formulation, 10 as --eval-episodes)")
    parser.add_argument("--episode-steps", default="5000",
                        help="steps per episode for steps to goal / on goal")
    parser.add_argument("--seed", default="0")
    parser.add_argument("--threads", default=None,
                        help="physics threads (default: all cores; the actor uses one, its "
                        "products are too small to gain from more)")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY:VALUE")


def command(args: argparse.Namespace) -> int:
    import os

    from mintime.config import parse_env_kwargs
    from mintime.rundir import RunDir
    from mintime.runtime import configure_torch

    scoring = args.formulation is not None
    episodes = parse_integer("--episodes", args.episodes or ("10" if scoring else "500"), 1)
    episode_steps = parse_integer("--episode-steps", args.episode_steps, 1)
    seed = parse_integer("--seed", args.seed, 0)
    threads = (parse_integer("--threads", args.threads, 1) if args.threads
               else os.cpu_count() or 1)
    extra = parse_env_kwargs(args.env_kwargs)
    configure_torch(1)  # the command owns its process: the actor's products are too small
    run = RunDir.open(args.run_dir)
    config = run.config()
    steps = run.snapshot_steps()
    if not steps:
        raise UserError(f"{run.snapshots} holds no snapshots")
    if args.all_snapshots:
        chosen = steps
    else:
        step = (steps[-1] if args.snapshot == "latest"
                else parse_integer("--snapshot", args.snapshot, 0))
        if step not in steps:
            raise UserError(f"no snapshot at step {step} in {run.snapshots}; have {steps}")
        chosen = [step]
    if scoring:
        if config.eval_every and not (run.path / "summary.json").is_file():
            raise UserError(f"{run.path} is still training with --eval-every (or was stopped): "
                            "it writes eval.csv itself; evaluate it once it is done")
        names = SCORED_FORMULATIONS if args.formulation == "all" else (args.formulation,)
        return _score_snapshots(run, config, chosen, names, episodes, seed, threads, extra)
    write_evaluation(run.path, chosen, episodes, episode_steps, seed, threads, extra)
    return 0


def load_policy(path: Path) -> Any:
    """The policy of a snapshot file, as a SAC agent that can act. The file is read with
    `mintime.rundir.load_state` (tensors and plain data only: no code in it runs); anything
    that is not a snapshot is a UserError naming the file."""
    from mintime.agents.sac import SAC
    from mintime.rundir import load_state
    from mintime.runtime import one_line

    try:
        state = load_state(Path(path))
        if state.get("agent") == "PixelSAC":
            from mintime.agents.pixel_sac import PixelSAC

            return PixelSAC.from_policy_state_dict(state["policy"])
        return SAC.from_policy_state_dict(state["policy"])
    except OSError as error:
        raise UserError(f"cannot read snapshot {path}: {error.strerror or error}") from None
    except KeyError as error:
        raise UserError(f"{path}: not a snapshot (it lacks {error})") from None
    except (ValueError, RuntimeError, TypeError, AttributeError, IndexError) as error:
        raise UserError(f"{path}: not a readable snapshot ({one_line(error)})") from None


def write_evaluation(run_dir: str | Path, snapshots: list[int] | None = None, episodes: int = 500,
                     episode_steps: int = 5000, seed: int = 0, threads: int = 1,
                     env_kwargs: dict[str, Any] | None = None, echo: bool = True) -> Path:
    """Steps to goal and steps on goal of a run's snapshots (default: the newest) into its
    `evaluation.csv`, replacing the file; a summary per snapshot on stdout when `echo`."""
    from mintime.files import atomic_write_text
    from mintime.rundir import RunDir
    from mintime.stats import mean_ci95

    def say(text: str) -> None:
        if echo:
            print(text)

    run = RunDir.open(run_dir)
    config = run.config()
    chosen = snapshots if snapshots is not None else run.snapshot_steps()[-1:]
    if not chosen:
        raise UserError(f"{run.snapshots} holds no snapshots")
    options = evaluation_env_options(config.env, config.env_kwargs, env_kwargs or {})
    lines = [",".join(EVALUATION_COLUMNS)]
    say(f"{config.env} ({config.formulation}): {episodes} episodes x {episode_steps:,} "
        f"steps per snapshot, deterministic policy, seed {seed}")
    for step in chosen:
        policy = load_policy(run.snapshots / f"step_{step}.pt")
        flags = goal_flags(policy, config.env, options, episodes, episode_steps, seed, threads)
        to_goal, on_goal = goal_metrics(flags)
        for i, (a, b) in enumerate(zip(to_goal, on_goal, strict=True)):
            lines.append(f"{step},{i},{'' if np.isnan(a) else int(a)},{int(b)}")
        reached = ~np.isnan(to_goal)
        say(f" snapshot step {step:,}")
        if reached.any():
            m, lo, hi = mean_ci95(to_goal[reached])
            say(f"  steps to goal  {m:9.1f}  95% CI [{lo:.1f}, {hi:.1f}]  "
                f"(episodes that reached the goal: {reached.sum()} of {episodes})")
        else:
            say(f"  steps to goal  -  (no episode reached the goal: 0 of {episodes})")
        m, lo, hi = mean_ci95(on_goal.astype(float))
        say(f"  steps on goal  {m:9.1f}  95% CI [{lo:.1f}, {hi:.1f}]")
    path = run.path / "evaluation.csv"
    atomic_write_text(path, "\n".join(lines) + "\n")
    # What produced it, so a rerun of the same protocol can be recognised (mintime reproduce).
    protocol = {"episodes": episodes, "episode_steps": episode_steps, "seed": seed,
                "snapshots": list(chosen)}
    atomic_write_text(run.path / "evaluation.json", json.dumps(protocol) + "\n")
    say(f"wrote {path}")
    return path


def _score_snapshots(run: Any, config: Any, chosen: list[int], names: tuple[str, ...],
                     episodes: int, seed: int, threads: int, extra: dict[str, Any]) -> int:
    """Cross-formulation scores of each chosen snapshot into eval.csv: rows of the same step
    and formulation are replaced, the others kept."""
    from mintime.files import read_csv, write_csv

    path = run.path / "eval.csv"
    kept = read_csv(path) if path.is_file() else []
    if kept and tuple(kept[0]) != EVAL_COLUMNS:
        raise UserError(f"{path}: its columns are not {','.join(EVAL_COLUMNS)}")
    limits = run_limits(config)
    print(f"{config.env} ({config.formulation}): {episodes} episodes per snapshot and "
          f"formulation, deterministic policy, seed {seed}; min-time scored with time limit "
          f"{limits['time_limit']}, reset penalty {limits['reset_penalty']}, "
          f"cut at {MIN_TIME_STEP_CAP:,} steps")
    print(f"  {'step':>9}  {'formulation':<11} {'return':>10}  95% CI")
    new = []
    for step in chosen:
        policy = load_policy(run.snapshots / f"step_{step}.pt")
        for score in cross_evaluate(policy, config.env, {**config.env_kwargs, **extra},
                                    episodes, seed, names, threads=threads, **limits):
            row = score.row(step)
            new.append(row)
            lo, hi = row["return_ci_low"], row["return_ci_high"]
            ci = "-" if lo is None else f"[{lo:.1f}, {hi:.1f}]"
            print(f"  {step:>9,}  {score.formulation:<11} {row['return_mean']:>10.1f}  {ci}")
    replaced = {(str(r["step"]), r["formulation"]) for r in new}
    rows = [r for r in kept if (r["step"], r["formulation"]) not in replaced] + new
    order = {name: i for i, name in enumerate(SCORED_FORMULATIONS)}
    rows.sort(key=lambda r: (int(r["step"]), order.get(r["formulation"], len(order))))
    write_csv(path, EVAL_COLUMNS, rows)
    print(f"wrote {path}")
    return 0
