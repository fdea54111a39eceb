"""Steps to goal and steps on goal of a trained policy (the paper's Sec. 4 evaluation).

The deterministic (mean) policy runs fixed-length episodes that do not end at the goal. Per
episode, `steps_to_goal` is the number of steps taken when the goal test first held (an
episode that never gets there is counted and reported, never hidden) and `steps_on_goal` the
number of steps at which it held. The episodes are stepped as one batch, with one batched actor
forward per step, so the paper's size (500 episodes x 5000 steps per policy) is practical.

The goal test is the env's in-target test (the guiding and contact formulations' goal: no
velocity condition), with the run's `env_kwargs` and any given here on top, so policies of
every formulation are judged alike.
"""

from __future__ import annotations

import argparse
from typing import Any, Protocol

import numpy as np

from mintime.errors import UserError

EVALUATION_COLUMNS = ("snapshot_step", "episode", "steps_to_goal", "steps_on_goal")


class Policy(Protocol):
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray: ...


def goal_metrics(in_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """From an (episodes, steps) boolean matrix of goal tests: steps to goal (NaN if never)
    and steps on goal, per episode."""
    in_goal = np.asarray(in_goal, dtype=bool)
    reached = in_goal.any(axis=1)
    first = np.argmax(in_goal, axis=1) + 1
    return np.where(reached, first, np.nan), in_goal.sum(axis=1)


def goal_flags(policy: Policy, env_id: str, env_options: dict[str, Any], episodes: int,
               episode_steps: int, seed: int = 0) -> np.ndarray:
    """Run `episodes` fixed-length episodes side by side; the goal test at every step."""
    from mintime.envs.registry import get_spec

    spec = get_spec(env_id)
    seeds = np.random.SeedSequence(seed).generate_state(episodes)
    envs = [spec.factory(seed=int(s), **env_options) for s in seeds]
    obs = np.stack([env.reset()[0] for env in envs])
    flags = np.zeros((episodes, episode_steps), dtype=bool)
    for t in range(episode_steps):
        actions = policy.act(obs, deterministic=True)
        for i, env in enumerate(envs):
            obs[i], _, _, _, info = env.step(actions[i])
            flags[i, t] = info["goal_reached"]
    return flags


def evaluation_env_options(env_id: str, run_env_kwargs: dict[str, Any],
                           extra: dict[str, Any]) -> dict[str, Any]:
    """The in-target goal test (contact formulation's defaults) plus the run's options."""
    from mintime.envs.registry import get_spec

    options = {**get_spec(env_id).defaults_for("contact"), **run_env_kwargs, **extra}
    options.pop("render_mode", None)
    return options


# -- the command ------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="a training run directory")
    parser.add_argument("--snapshot", default="latest", help="latest or a step in snapshots/")
    parser.add_argument("--episodes", default="500")
    parser.add_argument("--episode-steps", default="5000")
    parser.add_argument("--seed", default="0")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY:VALUE")


def command(args: argparse.Namespace) -> int:
    import torch

    from mintime.agents.sac import SAC
    from mintime.config import parse_env_kwargs
    from mintime.rundir import RunDir, atomic_write_text
    from mintime.stats import mean_ci95

    episodes = _positive_int("--episodes", args.episodes)
    episode_steps = _positive_int("--episode-steps", args.episode_steps)
    seed = _positive_int("--seed", args.seed, allow_zero=True)
    run = RunDir.open(args.run_dir)
    config = run.config()
    steps = run.snapshot_steps()
    if not steps:
        raise UserError(f"{run.snapshots} holds no snapshots")
    step = steps[-1] if args.snapshot == "latest" else _positive_int("--snapshot", args.snapshot)
    if step not in steps:
        raise UserError(f"no snapshot at step {step} in {run.snapshots}; have {steps}")
    path = run.snapshots / f"step_{step}.pt"
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        agent = SAC.from_policy_state_dict(state["policy"])
    except (OSError, RuntimeError, KeyError, EOFError) as error:
        raise UserError(f"{path}: not a readable snapshot ({error})") from None
    options = evaluation_env_options(config.env, config.env_kwargs,
                                     parse_env_kwargs(args.env_kwargs))
    flags = goal_flags(agent, config.env, options, episodes, episode_steps, seed)
    to_goal, on_goal = goal_metrics(flags)

    lines = [",".join(EVALUATION_COLUMNS)]
    for i, (a, b) in enumerate(zip(to_goal, on_goal, strict=True)):
        lines.append(f"{step},{i},{'' if np.isnan(a) else int(a)},{int(b)}")
    atomic_write_text(run.path / "evaluation.csv", "\n".join(lines) + "\n")

    reached = ~np.isnan(to_goal)
    print(f"{config.env} ({config.formulation}) snapshot step {step:,}: {episodes} episodes x "
          f"{episode_steps:,} steps, deterministic policy, seed {seed}")
    if reached.any():
        m, lo, hi = mean_ci95(to_goal[reached])
        print(f"  steps to goal  {m:9.1f}  95% CI [{lo:.1f}, {hi:.1f}]  "
              f"(episodes that reached the goal: {reached.sum()} of {episodes})")
    else:
        print(f"  steps to goal  -  (no episode reached the goal: 0 of {episodes})")
    m, lo, hi = mean_ci95(on_goal.astype(float))
    print(f"  steps on goal  {m:9.1f}  95% CI [{lo:.1f}, {hi:.1f}]")
    print(f"wrote {run.path / 'evaluation.csv'}")
    return 0


def _positive_int(flag: str, text: str, allow_zero: bool = False) -> int:
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"{flag} must be an integer, got {text!r}") from None
    if value < 0 or (value == 0 and not allow_zero):
        raise UserError(f"{flag} must be {'non-negative' if allow_zero else 'positive'}, "
                        f"got {value}")
    return value
