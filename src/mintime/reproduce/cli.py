"""The `mintime reproduce` command: its flags, checked into `Settings`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mintime.errors import UserError
from mintime.reproduce.settings import (
    FINAL_EPISODES,
    FINAL_STEPS,
    FORMULATION_ENVS,
    HIT_ENVS,
    SEEDS,
    STUDIES,
    TIMEOUT_ENVS,
    Settings,
)
from mintime.reproduce.studies import reproduce
from mintime.sweep.command import add_stack_arguments, positive
from mintime.sweep.scheduler import check_device
from mintime.values import number, parse_integer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study", choices=STUDIES)
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="where the runs, figures and report.md go (a rerun resumes)")
    parser.add_argument("--scale", default="1", help="multiply the step budgets (quick look)")
    parser.add_argument("--seeds", default=str(SEEDS), help="runs per curve")
    parser.add_argument("--envs", help="a comma-separated subset of the study's tasks")
    parser.add_argument("--time-limits", help="timeouts / hits: comma-separated time limits")
    parser.add_argument("--final-episodes", default=str(FINAL_EPISODES),
                        help="formulations: episodes per final policy")
    parser.add_argument("--final-steps", default=str(FINAL_STEPS),
                        help="formulations: steps per final-evaluation episode")
    parser.add_argument("--backend", default="local", choices=("local", "ray"))
    parser.add_argument("--workers", help="runs at once (default: all cores)")
    parser.add_argument("--address", help="a Ray cluster (--backend ray): auto or HOST:PORT")
    parser.add_argument("--quiet", action="store_true")
    add_stack_arguments(parser)  # the sweep's --batched, --max-stack, --device


def command(args: argparse.Namespace) -> int:
    settings = Settings(
        study=args.study, out=Path(args.out), scale=number("--scale", args.scale),
        seeds=parse_integer("--seeds", args.seeds, 1),
        envs=_envs(args.envs, args.study) if args.envs else None,
        time_limits=(tuple(parse_integer("--time-limits", t, 1)
                           for t in args.time_limits.split(",")) if args.time_limits else None),
        final_episodes=parse_integer("--final-episodes", args.final_episodes, 1),
        final_steps=parse_integer("--final-steps", args.final_steps, 1),
        backend=args.backend, workers=parse_integer("--workers", args.workers, 1)
        if args.workers else None, address=args.address, quiet=args.quiet,
        batched=args.batched, max_stack=positive("--max-stack", args.max_stack),
        device=check_device(args.device), command=_command_line(args))
    if args.time_limits and args.study == "formulations":
        raise UserError("--time-limits is for the timeouts and hits studies")
    if args.study == "hits" and (args.batched or args.max_stack or args.device):
        raise UserError("--batched, --max-stack and --device are for the formulations and "
                        "timeouts studies (hits trains nothing)")
    if args.max_stack and not args.batched:
        raise UserError("--max-stack is for --batched")
    if settings.out.exists() and not settings.out.is_dir():
        raise UserError(f"--out {settings.out} exists and is not a directory")
    try:
        return reproduce(settings)
    except KeyboardInterrupt:
        print(f"stopped; rerun the same command to continue ({settings.out})", file=sys.stderr)
        return 130


def _command_line(args: argparse.Namespace) -> str:
    """The command as typed, from the parsed flags (defaults left out)."""
    parts = ["mintime reproduce", args.study]
    for flag in ("scale", "seeds", "envs", "time_limits", "final_episodes", "final_steps",
                 "backend", "workers", "address", "max_stack", "device"):
        value = getattr(args, flag)
        default = {"scale": "1", "seeds": str(SEEDS), "final_episodes": str(FINAL_EPISODES),
                   "final_steps": str(FINAL_STEPS), "backend": "local"}.get(flag)
        if value is not None and value != default:
            parts.append(f"--{flag.replace('_', '-')} {value}")
    if args.batched:
        parts.append("--batched")
    return " ".join([*parts, "--out", args.out])


def _envs(text: str, study: str) -> tuple[str, ...]:
    valid = {"formulations": FORMULATION_ENVS, "timeouts": TIMEOUT_ENVS, "hits": HIT_ENVS}[study]
    envs = tuple(e.strip() for e in text.split(",") if e.strip())
    unknown = [e for e in envs if e not in valid]
    if unknown or not envs:
        raise UserError(f"--envs: {', '.join(unknown) or text!r} not in the {study} study's "
                        f"tasks ({', '.join(valid)})")
    return envs
