"""The learner: the agent, its replay buffer and the update schedule, written once.

Every mode runs this one class; only where it runs differs:

- `--mode sync`: in the training process, called by the actor loop after each cycle
  (`mintime.loops.handles.LocalLearner`);
- `--mode async` / `remote`: in its own spawned process, fed by a queue, its acting weights
  published through shared memory (`mintime.loops.learner_process`);
- `mintime learner` (remote-local): behind the transport, fed by a `LearnerEndpoint`
  (`mintime.loops.learner_server`).

The schedule has two rules, one per kind of caller:

- :meth:`Learner.updates_owed` (sync): one update each time `env_steps` crosses a multiple of
  `update_every`, once `env_steps >= warmup` and the buffer holds a batch. A sync run makes
  its random draws in exactly this order, so a resumed run repeats an uninterrupted one.
- :meth:`Learner.updates_allowed` (async, remote-local): a cap of `max_updates_per_step`
  updates per transition received after the warm-up; the learner updates while it is under
  the cap and waits for data when it is not.

A non-finite loss ends a run the same way in every mode: :meth:`Learner.update` raises
:class:`mintime.errors.TrainingDiverged` naming the step and the update, before anything of
that update is persisted, so the last good checkpoint is kept (exit status 1).

Stacked seeds: `StackedLearner` is the learners of N seeds of one run as one stack (one agent
whose networks carry a leading seed axis, one buffer with the same axis, the sync schedule of
`updates_owed`, per-seed metric sums; `update` reports which seeds diverged). Seed k's part
converts to and from an ordinary `Learner.state_dict`, so each seed's checkpoint is an
ordinary run's (`mintime.loops.stacked`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from mintime.config import TrainConfig
from mintime.errors import TrainingDiverged, UserError
from mintime.runtime import one_line

#: The losses and statistics of one update, in the order they are summed and logged.
METRIC_KEYS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")
#: What `Learner.state_dict` holds that every agent and buffer has (dotted paths): a
#: checkpoint that lacks one is invalid (`mintime.rundir.RunDir.load_checkpoint`).
LEARNER_STATE_KEYS = (
    *(f"agent.{k}" for k in ("act_dim", "config", "actor", "critic", "target_critic",
                             "log_alpha", "actor_opt", "critic_opt", "alpha_opt", "update_gen",
                             "act_gen")),
    *(f"buffer.{k}" for k in ("capacity", "act_dim", "size", "rng_state")),
    "learner.updates", "learner.received")


def seeds(seed: int) -> dict[str, int]:
    """Independent seeds for the env, the agent, the replay buffer and the evaluation
    episodes, from the run's one."""
    env, agent, buffer, evaluation = np.random.SeedSequence(seed).generate_state(4)
    return {"env": int(env), "agent": int(agent), "buffer": int(buffer),
            "eval": int(evaluation)}


def resolve_device(name: str) -> torch.device:
    """`--device`: "auto" is CUDA when there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {name}: CUDA is not available on this machine")
    return torch.device(name)


def _is_dict(space: Any) -> bool:
    import gymnasium as gym

    return isinstance(space, gym.spaces.Dict)


def make_agent(config: TrainConfig, observation_space: Any, action_space: Any,
               seed: int | list[int], device: torch.device) -> Any:
    """SAC for a vector observation; PixelSAC (Appendix A.2) for a `pixels` (+ `proprio`,
    `prev_action`) dict. A list of seeds: a stack of SAC agents (stacked seeds)."""
    act_dim = int(np.prod(action_space.shape))
    if _is_dict(observation_space):
        from mintime.agents.pixel_sac import PixelSAC

        space = observation_space
        proprio = int(np.prod(space["proprio"].shape)) if "proprio" in space.spaces else 0
        # Robot-style tasks observe their previous action; the networks then take it in too.
        sac_config = dataclasses.replace(config.pixel_sac_config(),
                                         previous_action="prev_action" in space.spaces)
        return PixelSAC(space["pixels"].shape, proprio, act_dim, sac_config, seed=seed,
                        device=device)
    from mintime.agents.sac import SAC

    return SAC(int(np.prod(observation_space.shape)), act_dim, config.sac_config(), seed=seed,
               device=device)


def make_buffer(config: TrainConfig, observation_space: Any, action_space: Any,
                seed: int | list[int], device: torch.device, size: int | None = None) -> Any:
    """A flat replay buffer for vectors, a frame buffer (uint8 pixels) for a dict. A list of
    seeds: a stack of flat buffers."""
    size = config.buffer_size if size is None else size
    if _is_dict(observation_space):
        from mintime.replay import PixelReplayBuffer

        return PixelReplayBuffer(size, observation_space, action_space, seed=seed,
                                 device=device)
    from mintime.replay import ReplayBuffer

    return ReplayBuffer(observation_space.shape, int(np.prod(action_space.shape)), size,
                        seed=seed, device=device)


def divergence(what: str, step: int, updates: int, checkpoints: Any) -> TrainingDiverged:
    """The one way a run reports a non-finite loss (`what`: which, and where)."""
    return TrainingDiverged(f"non-finite {what} at step {step:,} (update {updates:,}); "
                            f"stopped without saving, the last good checkpoint in "
                            f"{checkpoints} is kept")


class Learner:
    """Agent + replay buffer + update schedule + metric sums + checkpoint state.

    `observation_space` / `action_space` are the task's spaces, never the task: on a robot or
    an env server there is only one task, and it is not here. `checkpoints` names where the
    caller keeps its checkpoints (for the divergence message).
    """

    def __init__(self, config: TrainConfig, observation_space: Any, action_space: Any,
                 device: torch.device, checkpoints: Any = "the run directory",
                 buffer_size: int | None = None) -> None:
        seed = seeds(config.seed)
        self.config = config
        self.device = device
        self.checkpoints = checkpoints
        self.agent = make_agent(config, observation_space, action_space, seed["agent"], device)
        self.buffer = make_buffer(config, observation_space, action_space, seed["buffer"],
                                  device, buffer_size)
        self.updates = 0  # updates done, summed over resumes
        self.received = 0  # transitions added, summed over resumes
        self.metric_sum = torch.zeros(len(METRIC_KEYS), device=device)
        self.metric_count = 0

    # -- data --------------------------------------------------------------------------------
    def add(self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool
            ) -> None:
        """Store one transition (`terminated`, never `done`: a timeout bootstraps)."""
        self.buffer.add(obs, action, reward, next_obs, terminated)
        self.received += 1

    # -- the schedule ------------------------------------------------------------------------
    def updates_owed(self, env_steps_before: int, env_steps: int) -> int:
        """Sync: the updates due after the env went from `env_steps_before` to `env_steps`
        (one per `update_every` multiple crossed, after the warm-up, with a batch stored)."""
        return updates_owed(self.config, env_steps_before, env_steps, len(self.buffer))

    def updates_allowed(self) -> int:
        """Async / remote-local: the cap on the updates done so far, `max_updates_per_step`
        per transition received after the warm-up (never below the updates already done)."""
        c = self.config
        if self.received < c.warmup or len(self.buffer) < c.batch_size:
            return self.updates
        return max(self.updates,
                   math.floor(c.max_updates_per_step * (self.received - c.warmup + 1)))

    # -- one update --------------------------------------------------------------------------
    def update(self, step: int) -> torch.Tensor:
        """One SAC update on a sampled batch; its metrics (in `METRIC_KEYS` order) are added
        to the running sums and returned. `step` is the caller's step, for the message of
        the TrainingDiverged raised when a metric is not finite."""
        metrics = self.agent.update(self.buffer.sample(self.config.batch_size))
        values = torch.stack([metrics[k] for k in METRIC_KEYS])
        self.updates += 1
        if not bool(torch.isfinite(values).all()):
            bad = [k for k, v in zip(METRIC_KEYS, values.tolist(), strict=True)
                   if not np.isfinite(v)]
            raise divergence(", ".join(bad), step, self.updates, self.checkpoints)
        self.metric_sum += values
        self.metric_count += 1
        return values

    def take_metrics(self) -> dict[str, float]:
        """The metric means since the last call (empty when no update happened)."""
        if not self.metric_count:
            return {}
        means = (self.metric_sum / self.metric_count).tolist()
        self.metric_sum.zero_()
        self.metric_count = 0
        return dict(zip(METRIC_KEYS, means, strict=True))

    # -- what is persisted -------------------------------------------------------------------
    def state_dict(self, copy: bool = False) -> dict[str, Any]:
        """Checkpoint state (agent with optimizers and generators, the whole buffer, counts,
        metric sums, torch's global generator). `copy`: safe to keep while updates go on."""
        agent = self.agent.state_dict()
        if copy:
            import copy as copying

            agent = copying.deepcopy(agent)
        return {"agent": agent, "buffer": self.buffer.state_dict(copy=True),
                "learner": {"updates": self.updates, "received": self.received},
                # (a copy: `.cpu()` of a CPU tensor is the tensor itself, and the learner
                # process's queue shares it into shared memory while updates add to it)
                "metric_sum": self.metric_sum.to("cpu", copy=True),
                "metric_count": self.metric_count,
                "torch_rng": torch.get_rng_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict`; a UserError (one line) for a state that does not fit."""
        with state_fits("learner"):
            self.agent.load_state_dict(state["agent"])
            self.buffer.load_state_dict(state["buffer"])
            self.updates = int(state["learner"]["updates"])
            self.received = int(state["learner"]["received"])
            if "metric_sum" in state:
                self.metric_sum = state["metric_sum"].to(self.device)
                self.metric_count = int(state["metric_count"])
            if "torch_rng" in state:
                torch.set_rng_state(state["torch_rng"])

    def snapshot(self, env_steps: int) -> dict[str, Any]:
        """A policy snapshot's payload (`snapshots/step_N.pt`): what `mintime evaluate` and
        `--mode eval` load."""
        return snapshot_payload(self.agent, env_steps, self.config)


class StackedLearner:
    """The learners of N seeds of one run as one stack (stacked seeds): one agent whose
    networks carry a leading seed axis, one replay buffer with the same axis, and the sync
    schedule, which every seed follows together because their envs step in lockstep.

    Seed k is exactly the ordinary `Learner` of `config.replace(seed=run_seeds[k])`: the
    agent and buffer are seeded from each run seed as a single run's are, and
    :meth:`lane_state` / :meth:`load_lane_states` convert to and from N ordinary
    `Learner.state_dict`s, so each seed's checkpoint is an ordinary run's. Vector observations
    (SAC) only.

    A seed whose update is not finite is reported by :meth:`update` and left to the caller
    to stop; no arithmetic crosses seeds, so the others go on exactly as alone.
    """

    def __init__(self, config: TrainConfig, run_seeds: list[int], observation_space: Any,
                 action_space: Any, device: torch.device) -> None:
        if _is_dict(observation_space):
            raise UserError("stacked seeds train vector-observation (SAC) tasks only; "
                            "train pixel tasks one seed per process")
        per_seed = [seeds(s) for s in run_seeds]
        self.config = config
        self.run_seeds = list(run_seeds)
        self.device = device
        self.agent = make_agent(config, observation_space, action_space,
                                [s["agent"] for s in per_seed], device)
        self.buffer = make_buffer(config, observation_space, action_space,
                                  [s["buffer"] for s in per_seed], device)
        n = len(run_seeds)
        self.updates = 0  # updates done (every seed did each), summed over resumes
        self.received = 0  # transitions added per seed, summed over resumes
        self.metric_sum = torch.zeros(n, len(METRIC_KEYS), device=device)
        self.metric_count = np.zeros(n, dtype=np.int64)

    def add(self, obs: Any, action: Any, reward: Any, next_obs: Any, terminated: Any) -> None:
        """Store one transition per seed, `(N, ...)` each."""
        self.buffer.add(obs, action, reward, next_obs, terminated)
        self.received += 1

    def updates_owed(self, env_steps_before: int, env_steps: int) -> int:
        """As `Learner.updates_owed`: every seed has taken the same env steps."""
        return updates_owed(self.config, env_steps_before, env_steps, len(self.buffer))

    def update(self) -> dict[int, str]:
        """One update of every seed. Returns the seeds (indices) whose metrics were not finite,
        each with the names of those metrics; the finite seeds' metrics are added to their
        sums."""
        metrics = self.agent.update(self.buffer.sample(self.config.batch_size))
        values = torch.stack([metrics[k] for k in METRIC_KEYS], dim=1)  # (N, metrics)
        self.updates += 1
        finite = torch.isfinite(values).all(dim=1)
        self.metric_sum += torch.where(finite[:, None], values, 0.0)
        finite_np = finite.cpu().numpy()
        self.metric_count += finite_np
        if finite_np.all():
            return {}
        bad = values.cpu().numpy()
        return {int(k): ", ".join(name for name, v in zip(METRIC_KEYS, bad[k], strict=True)
                                  if not np.isfinite(v))
                for k in np.flatnonzero(~finite_np)}

    def take_metrics(self, lane: int) -> dict[str, float]:
        """Seed `lane`'s metric means since its last call (empty when no update happened)."""
        count = int(self.metric_count[lane])
        if not count:
            return {}
        means = (self.metric_sum[lane] / count).tolist()
        self.metric_sum[lane].zero_()
        self.metric_count[lane] = 0
        return dict(zip(METRIC_KEYS, means, strict=True))

    # -- what is persisted: one ordinary learner state per seed -------------------------------
    def lane_state(self, lane: int) -> dict[str, Any]:
        """Seed `lane`'s state as an ordinary `Learner.state_dict` (copies)."""
        return {"agent": self.agent.seed_state_dict(lane),
                "buffer": self.buffer.seed_state_dict(lane, copy=True),
                "learner": {"updates": self.updates, "received": self.received},
                "metric_sum": self.metric_sum[lane].to("cpu", copy=True),
                "metric_count": int(self.metric_count[lane]),
                "torch_rng": torch.get_rng_state()}

    def load_lane_states(self, states: list[dict[str, Any]]) -> None:
        """Restore one ordinary learner state per seed; a UserError (one line) for states
        that do not fit this stack or were not saved together."""
        with state_fits("learner"):
            self.agent.load_seed_state_dicts([s["agent"] for s in states])
            self.buffer.load_seed_state_dicts([s["buffer"] for s in states])
            counts = {(int(s["learner"]["updates"]), int(s["learner"]["received"]))
                      for s in states}
            if len(counts) != 1:
                raise UserError(f"the seeds' checkpoints were not saved together (updates, "
                                f"transitions: {sorted(counts)})")
            self.updates, self.received = counts.pop()
            for k, s in enumerate(states):
                self.metric_sum[k] = s["metric_sum"].to(self.device)
                self.metric_count[k] = int(s["metric_count"])

    def lane_agent(self, lane: int) -> Any:
        """Seed `lane`'s policy as an ordinary agent (for evaluation: it acts, never learns)."""
        return type(self.agent).from_policy_state_dict(
            self.agent.seed_policy_state_dict(lane), device=self.device)

    def snapshot(self, lane: int, env_steps: int, config: TrainConfig) -> dict[str, Any]:
        """Seed `lane`'s policy snapshot: an ordinary run's."""
        return snapshot_payload(self.agent, env_steps, config,
                                self.agent.seed_policy_state_dict(lane))


def snapshot_payload(agent: Any, env_steps: int, config: TrainConfig,
                     policy: dict[str, Any] | None = None) -> dict[str, Any]:
    """The snapshot of `agent`'s policy (for an actor that holds a policy, not a learner);
    `policy`: one seed's policy state of a stacked agent."""
    return {"env_steps": env_steps, "agent": type(agent).__name__,
            "policy": agent.policy_state_dict() if policy is None else policy,
            "config": config.to_dict()}


def updates_owed(config: TrainConfig, env_steps_before: int, env_steps: int, stored: int
                 ) -> int:
    """The sync schedule: one update per `update_every` multiple that `env_steps` crossed, once
    `env_steps >= warmup` and `stored` transitions hold a batch."""
    crossed = env_steps // config.update_every - env_steps_before // config.update_every
    if crossed and env_steps >= config.warmup and stored >= config.batch_size:
        return crossed
    return 0


@contextlib.contextmanager
def state_fits(what: str) -> Iterator[None]:
    """Loading a checkpoint's `what` state inside: a UserError (one line) when it lacks a key or
    does not fit this run (wrong shapes, types), instead of a traceback."""
    try:
        yield
    except KeyError as error:
        raise UserError(f"the checkpoint's {what} state lacks {error}") from None
    except (TypeError, ValueError, RuntimeError, AttributeError, IndexError) as error:
        raise UserError(f"the checkpoint's {what} state does not fit this run "
                        f"({one_line(error, True)})") from None
