"""The studies and their sizes: the paper's where it gives them, mintime's where it gives none
(`docs/reproduce.md`, and each report's table of provenance), and one invocation's settings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

STUDIES = ("formulations", "timeouts", "hits")
#: The paper's runs per curve (Secs. 4 and 5).
SEEDS = 30
#: Sec. 5's budgets, as the paper's code ran them (used for Sec. 4 as well: mintime's choice).
BUDGETS = {"reacher-easy": 200_000, "reacher-hard": 500_000, "ball-in-cup": 300_000}
FORMULATION_ENVS = ("reacher-easy", "reacher-hard")
FORMULATIONS = ("guiding", "contact", "min-time")
#: Sec. 4 scores the policies on the other formulations' tasks every 10K steps.
EVAL_EVERY = 10_000
EVAL_EPISODES = 10
#: Sec. 4: "500 episodes, lasting 5K timesteps each".
FINAL_EPISODES = 500
FINAL_STEPS = 5000
TIMEOUT_ENVS = ("ball-in-cup", "reacher-easy", "reacher-hard")
#: The paper's code for Sec. 5's learning curves.
TIMEOUT_TIME_LIMITS = (50, 100, 500, 1000, 5000)
#: Appendix A.1: "for experiments in Sec. 5, the warm-up time steps is set to 20000".
TIMEOUT_WARMUP = 20_000
HIT_ENVS = TIMEOUT_ENVS
#: The reset penalty of Sec. 5's runs and hit counts (the paper's code's), charged alike by
#: both: the diagnostic measures the task the runs train on.
RESET_PENALTY = 20
#: How the final policies act in Sec. 4's evaluation: both ways, side by side in the report.
#: "sampled" is the paper's released evaluation (its actor's sampled action), "deterministic"
#: (tanh of the mean) mintime's default.
FINAL_ACTIONS = ("sampled", "deterministic")


@dataclass
class Settings:
    """One invocation of a study: which study, its sizes (`--scale`, `--seeds`, ...), where
    it goes and how its runs are scheduled (`--backend`, `--workers`, `--address`;
    `--batched`, `--max-stack`, `--device`: the sweep's)."""

    study: str
    out: Path
    scale: float = 1.0
    seeds: int = SEEDS
    envs: tuple[str, ...] | None = None  # None: the study's
    time_limits: tuple[int, ...] | None = None  # timeouts / hits; None: the study's
    final_episodes: int = FINAL_EPISODES
    final_steps: int = FINAL_STEPS
    backend: str = "local"
    workers: int | None = None
    address: str | None = None
    #: The seeds of a curve trained as one stacked learner (`mintime sweep --batched`).
    batched: bool = False
    max_stack: int | None = None
    device: str | None = None
    quiet: bool = False
    command: str = ""


def scaled(steps: int, scale: float, floor: int = 1000) -> int:
    """A step budget times `scale`, in whole hundreds, at least `floor`."""
    return max(floor, round(steps * scale / 100) * 100)


def eval_every(steps: int) -> int:
    """Sec. 4's every 10K steps; a scaled-down budget still gets about 20 points per curve."""
    return min(EVAL_EVERY, max(1000, steps // 20))


def velocity_free(env: str) -> dict[str, Any]:
    """Sec. 5's goal as the paper's released code ran it: no velocity condition (reacher;
    mintime's minimum-time default has one); ball-in-cup has none to drop."""
    from mintime.registry import get_spec

    return {"velocity_tolerance": None} if "velocity_tolerance" in get_spec(env).options else {}


def hits_plan(settings: Settings, env: str, time_limits: tuple[int, ...]) -> dict[str, Any]:
    """The `mintime.hits.count_hits` arguments of Sec. 5's diagnostic on `env` (the timeouts
    and the hits studies): the released code's goal and `RESET_PENALTY`, as the runs train."""
    return {"env_id": env, "time_limits": time_limits, "seeds": list(range(settings.seeds)),
            "reset_penalty": RESET_PENALTY, "env_kwargs": velocity_free(env)}


def timeouts_plan(settings: Settings, env: str) -> tuple[dict[str, Any], dict[str, Any],
                                                         dict[str, list[Any]]]:
    """The timeouts study on `env`: its diagnostic (`hits_plan`), and its sweep's base config
    and grid, whose runs have the diagnostic's env options and reset penalty."""
    time_limits = settings.time_limits or TIMEOUT_TIME_LIMITS
    steps = scaled(BUDGETS[env], settings.scale)
    hits = hits_plan(settings, env, time_limits)
    base = {"formulation": "min-time", "steps": steps,
            "warmup": scaled(TIMEOUT_WARMUP, settings.scale),
            "env_kwargs": dict(hits["env_kwargs"]), "reset_penalty": hits["reset_penalty"],
            "checkpoint_every": min(10_000, max(1000, steps // 10)),
            "save_every": max(1000, steps // 4)}
    return hits, base, {"time_limit": list(time_limits), "seed": list(range(settings.seeds))}
