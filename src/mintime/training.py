"""The composition root of `mintime train`: picks the mode and builds env + learner + loop.

Every mode runs the one actor loop (`mintime.loops.actor.ActorLoop`); they differ only in the
pieces built here:

| `--mode`       | env                                 | learner handle (where it learns)      |
|----------------|-------------------------------------|---------------------------------------|
| `sync`         | the task                            | `LocalLearner`: this process          |
| `async`        | the task                            | `LearnerProcess`: a spawned process   |
| `remote`       | formulation here, GoalEnv on an     | `LearnerProcess`                      |
|                | env server (`RemoteGoalEnv`)        |                                       |
| `remote-local` | the task                            | `RemoteLearner`: `mintime learner`    |
| `eval`         | the task                            | `PolicyOnly`: a snapshot, no learning |

and the pacer (the real-time clock and `timing.csv`): every mode but plain sync has one, and
plain sync too with `--realtime` or `--action-repeat`.

Only the CLI and the sweep import this module.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mintime.config import TrainConfig
from mintime.curriculum import parse_curriculum
from mintime.errors import UserError
from mintime.learner import LEARNER_STATE_KEYS, Learner, resolve_device, seeds
from mintime.loops.actor import ActorLoop
from mintime.loops.handles import LearnerHandle, LocalLearner, PolicyOnly
from mintime.realtime import Pacer
from mintime.registry import make
from mintime.rundir import RunDir


def train(config: TrainConfig, run_dir: str | Path, quiet: bool = False,
          token: str | None = None, own_process: bool = True) -> int:
    """Start a new run in `run_dir` (refused if it exists); returns the exit status.

    `own_process`: the caller owns this process, so torch's threads (`--threads`) and
    denormal flushing are set for it (`mintime.runtime.configure_torch`)."""
    run = RunDir.create(run_dir, config)
    config = choose_time_limit(config, run)
    loop = build_loop(config, run, quiet, token, own_process)
    record_goal_condition(loop, run)
    return loop.train()


def resume(run_dir: str | Path, steps: int | None = None, quiet: bool = False,
           token: str | None = None, own_process: bool = True) -> int:
    """Continue the run in `run_dir` from its newest valid checkpoint (`steps`: a new budget)."""
    run = RunDir.open(run_dir)
    if (run.path / "learner.json").is_file():
        raise UserError(f"{run.path} is the run directory of a learner (mintime learner), not "
                        f"of mintime train: continue it with mintime learner --resume")
    config = run.config()
    state = run.load_checkpoint(checkpoint_keys(config))
    if steps is not None:  # written with the run's first write: a refused resume changes nothing
        config = config.replace(steps=steps)
        run.stage_config(config)
    config = choose_time_limit(config, run)  # a run stopped during its diagnostic
    if state is None:
        print(f"warning: {run.path} has no checkpoint; starting it again from step 0",
              file=sys.stderr)
    loop = build_loop(config, run, quiet, token, own_process)
    if config.goal_condition is None:  # a run from before goal conditions were recorded
        record_goal_condition(loop, run, staged=True)
    return loop.train(state, resuming=True)


def record_goal_condition(loop: ActorLoop, run: RunDir, staged: bool = False) -> None:
    """config.yaml records the goal condition of the env the run trains on, in words
    (`describe_goal()`, with the run's env options); `staged`: with the run's first write."""
    describe = getattr(loop.env.unwrapped, "describe_goal", None)
    if describe is None:
        return
    loop.config = loop.config.replace(goal_condition=str(describe()))
    if staged:
        run.stage_config(loop.config)
    else:
        run.write_config(loop.config)


def checkpoint_keys(config: TrainConfig) -> tuple[str, ...]:
    """What a checkpoint of `config`'s run must hold to be resumed (`RunDir.load_checkpoint`
    skips one that lacks any): the actor loop's state and its mode's learner's."""
    keys = ("counters.step", "counters.env_steps", "env", "obs", "recent", "logs")
    if config.mode == "remote-local":
        return (*keys, "agent", "transport.stream", "transport.sent", "transport.unpersisted")
    if config.mode in ("async", "remote"):
        keys = (*keys, "actor_act_gen")
    return (*keys, *LEARNER_STATE_KEYS)


def build_loop(config: TrainConfig, run: RunDir, quiet: bool = False, token: str | None = None,
               own_process: bool = False) -> ActorLoop:
    """The actor loop of `config.mode`, with its env, learner handle and pacer."""
    if own_process:
        from mintime.runtime import configure_torch

        configure_torch(config.threads)  # before any parallel op: worker threads inherit it
    device = resolve_device(config.device)
    env = make_env(config, token, seeds(config.seed)["env"])
    spaces = (env.observation_space, env.action_space)
    handle: LearnerHandle
    if config.mode == "sync":
        handle = LocalLearner(Learner(config, *spaces, device, checkpoints=run.checkpoints))
    elif config.mode in ("async", "remote"):
        from mintime.loops.learner_process import LearnerProcess

        handle = LearnerProcess(config, *spaces, checkpoints=run.checkpoints)
    elif config.mode == "remote-local":
        from mintime.loops.remote_learner import RemoteLearner

        handle = RemoteLearner(config, *spaces, token)
    else:  # eval
        handle = PolicyOnly(load_policy(config.policy), config.policy)
    pacer = None
    if config.mode != "sync" or config.realtime or config.action_repeat != 1:
        # A robot task with realtime on paces its own command cycles: then only measure them.
        clock = config.realtime and not getattr(env.unwrapped, "paces_itself", False)
        pacer = Pacer(config.dt, clock, config.realtime_priority)
    return ActorLoop(config, run, env, handle, pacer, quiet)


def make_env(config: TrainConfig, token: str | None, seed: int) -> Any:
    """The run's task; `--mode remote`: its GoalEnv on the env server, its formulation here."""
    if config.mode == "remote":
        from mintime.remote.env_server import make_remote

        if not token:
            raise UserError("--mode remote needs --token SECRET (or MINTIME_TOKEN)")
        return make_remote(config, token, seed)
    return make(config.env, formulation=config.formulation, seed=seed, **config.env_options())


def load_policy(path: str | None) -> Any:
    """`--policy`: a snapshot's policy (a UserError if there is no such file)."""
    from mintime.evaluate import load_policy as load

    if not path or not Path(path).is_file():
        raise UserError(f"--policy {path}: no such snapshot file")
    return load(Path(path))


def check_task(config: TrainConfig, stacked: bool = False) -> None:
    """Raise UserError now if the run's task cannot be built (before any file is written);
    `stacked`: nor its learner as a stack of seeds."""
    import numpy as np
    import torch

    options = config.env_options()
    if options.get("time_limit") == "auto":
        options["time_limit"] = 1
    if config.mode == "remote":  # the env is on the env server: check the names only
        from mintime.registry import split_options

        split_options(config.env, config.formulation, options)
        return
    env = make(config.env, formulation=config.formulation, **options)
    # The networks must fit the observations (a pixel encoder needs a large enough image).
    if stacked:
        from mintime.learner import StackedLearner

        StackedLearner(config.replace(buffer_size=min(config.buffer_size, 1000)), [0, 1],
                       env.observation_space, env.action_space, torch.device("cpu"))
    Learner(config, env.observation_space, env.action_space, torch.device("cpu"),
            buffer_size=min(config.buffer_size, 1000))
    if config.curriculum:
        curriculum = parse_curriculum(config.curriculum)
        curriculum.apply(env, 0)  # a UserError if the env has no such goal parameter
        curriculum.apply(env, curriculum.steps)
    if config.mode == "eval":  # the policy must fit the task
        policy = load_policy(config.policy)
        obs_dim = int(np.prod(env.observation_space.shape or (0,)))
        act_dim = int(np.prod(env.action_space.shape))
        dims = (getattr(policy, "obs_dim", obs_dim), getattr(policy, "act_dim", act_dim))
        if dims != (obs_dim, act_dim):
            raise UserError(f"--policy {config.policy}: its (obs_dim, act_dim) {dims} do not "
                            f"fit {config.env}'s {(obs_dim, act_dim)}")
    env.close()


def choose_time_limit(config: TrainConfig, run: RunDir) -> TrainConfig:
    """--time-limit auto: the initial-policy target-hit diagnostic picks the time limit.

    The diagnostic (Sec. 5) goes to `hits/` in the run directory; the chosen time limit and
    the recommendation go into the config, so `config.yaml` repeats the run without it. It
    measures the task the run trains on: the run's env options, reset penalty and budget
    counter.
    """
    if config.formulation != "min-time" or config.time_limit != "auto":
        return config
    from mintime import hits

    hit_seeds = list(range(config.seed, config.seed + config.hits_seeds))
    result = hits.count_hits(config.env, config.hits_time_limits, hit_seeds,
                             steps=config.hits_steps, reset_penalty=config.reset_penalty,
                             policy="squashed", env_kwargs=config.env_kwargs,
                             budget_counter=config.budget_counter)
    recommendation = hits.recommend(result, threshold=config.hits_threshold)
    hits.write_outputs(result, recommendation, run.path / "hits")
    print(f"--time-limit auto: {recommendation.message}", file=sys.stderr)
    config = config.replace(time_limit=recommendation.time_limit, auto_time_limit={
        "time_limit": recommendation.time_limit,
        "mean_hits": recommendation.mean_hits,
        "threshold": recommendation.threshold,
        "meets_threshold": recommendation.meets_threshold,
        "seeds": hit_seeds, "steps": config.hits_steps, "policy": "squashed",
        "budget_counter": config.budget_counter,
        "details": "hits/hits.csv",
    })
    run.write_config(config)
    return config


# -- stacked seeds ---------------------------------------------------------------------------
def train_stacked(config: TrainConfig, seeds: Sequence[int], run_dirs: Sequence[str | Path],
                  quiet: bool = False, own_process: bool = True) -> dict[int, int]:
    """Train `config` once per seed as one stack of seeds in this process (stacked seeds):
    seed k's run is `config.replace(seed=k)` in `run_dirs[k]`, exactly the ordinary run.
    Returns each seed's exit status (0 done or stopped by a signal, 1 diverged).

    A directory that does not exist is a new run; one with a `summary.json` is finished and
    skipped; the members of an earlier stack (their `stack.json`) resume together from the
    group's last checkpoint. Sync mode and vector observations (SAC) only.
    """
    from mintime.loops.stacked import read_stack

    seeds = [int(s) for s in seeds]
    paths = [Path(d) for d in run_dirs]
    if not seeds or len(seeds) != len(paths):
        raise UserError(f"train_stacked: {len(seeds)} seeds for {len(paths)} run directories")
    if len(set(seeds)) != len(seeds) or len({p.resolve() for p in paths}) != len(paths):
        raise UserError("train_stacked: each seed needs its own seed value and run directory")
    check_stackable(config)
    statuses: dict[int, int] = {}
    fresh: list[tuple[int, Path]] = []
    groups: dict[tuple[str, ...], list[tuple[int, Path]]] = {}
    for seed, path in zip(seeds, paths, strict=True):
        if (path / "summary.json").is_file():
            statuses[seed] = 0
        elif not path.exists():
            fresh.append((seed, path))
        elif (stack := read_stack(path)) is not None:
            groups.setdefault(tuple(stack["run_dirs"]), []).append((seed, path))
        else:
            raise UserError(f"{path} is an ordinary run, not a member of a stack: continue it "
                            f"alone with mintime train --resume {path}")
    for members in groups.values():
        statuses.update(_resume_stack(members, quiet, own_process))
    if fresh:
        statuses.update(_new_stack(config, fresh, quiet, own_process))
    return {seed: statuses[seed] for seed in seeds}  # (in the caller's order)


def check_stackable(config: TrainConfig) -> None:
    """A UserError unless `config`'s runs can share a stack: the sync loop, one env step per
    cycle, no real-time clock."""
    if config.mode != "sync" or config.realtime or config.action_repeat != 1:
        raise UserError(f"stacked seeds train --mode sync without --realtime or "
                        f"--action-repeat (this run: --mode {config.mode})")


def _new_stack(config: TrainConfig, members: list[tuple[int, Path]], quiet: bool,
               own_process: bool) -> dict[int, int]:
    check_task(config, stacked=True)  # before any directory is made
    from mintime.loops.stacked import write_stack_files

    paths = [p for _, p in members]
    runs = [RunDir.create(path, config.replace(seed=seed)) for seed, path in members]
    write_stack_files(paths, {"seeds": [s for s, _ in members], "run_dirs": [p.name for p in paths],
                              "device": config.device, "stack": len(members), "checkpoint": None})
    configs = [choose_time_limit(config.replace(seed=seed), run)
               for (seed, _), run in zip(members, runs, strict=True)]
    stack = _build_stack(configs, runs, paths, quiet, own_process)
    for lane, run in zip(stack.lanes, runs, strict=True):
        record_goal_condition(lane, run)
    return stack.train(None, resuming=False)


def _resume_stack(members: list[tuple[int, Path]], quiet: bool, own_process: bool
                  ) -> dict[int, int]:
    from mintime.loops.stacked import read_stack

    stack_file = read_stack(members[0][1])
    assert stack_file is not None
    record = stack_file.get("checkpoint") or {}
    runs = [RunDir.open(path) for _, path in members]
    configs = [run.config() for run in runs]
    states = None
    if record:
        states = []
        for (seed, path), run, config in zip(members, runs, configs, strict=True):
            step = record.get("steps", {}).get(str(seed))
            if step is None:
                raise UserError(f"{path / 'stack.json'} records no checkpoint of seed {seed}")
            states.append(run.load_checkpoint(checkpoint_keys(config), step=int(step)))
    group = [path.parent / name for name in stack_file["run_dirs"]]
    stack = _build_stack(configs, runs, group, quiet, own_process,
                         stopped=stack_file.get("stopped"), group_seeds=stack_file["seeds"])
    return stack.train(states, resuming=True)


def _build_stack(configs: list[TrainConfig], runs: list[RunDir], group: list[Path],
                 quiet: bool, own_process: bool, stopped: dict[str, str] | None = None,
                 group_seeds: list[int] | None = None) -> Any:
    """The lanes (one ordinary actor loop per seed) around one stacked learner."""
    from mintime.learner import StackedLearner
    from mintime.loops.stacked import LaneHandle, StackedRun

    first = configs[0]
    def same(c: TrainConfig) -> bool:  # (--time-limit auto may choose per seed)
        return c.replace(seed=first.seed, time_limit=first.time_limit,
                         auto_time_limit=first.auto_time_limit) == first

    if not all(same(c) for c in configs[1:]):
        raise UserError(f"the runs in {', '.join(str(r.path) for r in runs)} differ in more "
                        f"than their seed: they cannot share a stack")
    check_stackable(first)
    if own_process:
        from mintime.runtime import configure_torch

        configure_torch(first.threads)
    device = resolve_device(first.device)
    envs = [make_env(c, None, seeds(c.seed)["env"]) for c in configs]
    learner = StackedLearner(first, [c.seed for c in configs], envs[0].observation_space,
                             envs[0].action_space, device)
    lanes = [ActorLoop(c, run, env, LaneHandle(learner, k, c), None, quiet=True)
             for k, (c, run, env) in enumerate(zip(configs, runs, envs, strict=True))]
    return StackedRun(lanes, learner, group, str(device), quiet, stopped, group_seeds)
