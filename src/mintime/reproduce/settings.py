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


@dataclass
class Settings:
    """One invocation of a study: which study, its sizes (`--scale`, `--seeds`, ...), where
    it goes and how its runs are scheduled (`--backend`, `--workers`, `--address`)."""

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
    quiet: bool = False
    command: str = ""


def scaled(steps: int, scale: float, floor: int = 1000) -> int:
    """A step budget times `scale`, in whole hundreds, at least `floor`."""
    return max(floor, round(steps * scale / 100) * 100)


def eval_every(steps: int) -> int:
    """Sec. 4's every 10K steps; a scaled-down budget still gets about 20 points per curve."""
    return min(EVAL_EVERY, max(1000, steps // 20))


def velocity_free(env: str) -> dict[str, Any]:
    """Sec. 5's goal: no velocity condition (reacher); ball-in-cup has none to drop."""
    from mintime.registry import get_spec

    return {"velocity_tolerance": None} if "velocity_tolerance" in get_spec(env).options else {}
