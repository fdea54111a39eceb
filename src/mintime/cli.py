"""The `mintime` command line.

Every sub-command lives in `COMMANDS`; a user error (unknown env, bad number, missing or
corrupt file) ends in one line on stderr and exit status 2. Bugs raise.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

import mintime
from mintime.errors import UserError


def _envs_command(args: argparse.Namespace) -> int:
    from mintime.envs.registry import ENVS
    from mintime.formulations import FORMULATIONS

    print("Environments (mintime.make(ID, formulation=..., **options)):")
    width = max(len(spec.id) for spec in ENVS.values())
    for spec in ENVS.values():
        print(f"  {spec.id:<{width}}  {spec.gym_id:<28} {spec.description}")
        for name, default in spec.options.items():
            per_formulation = {
                f: spec.formulation_defaults[f][name]
                for f in spec.formulation_defaults
                if name in spec.formulation_defaults[f]
            }
            extra = "".join(f"; {f}: {v!r}" for f, v in per_formulation.items())
            print(f"  {'':<{width}}    {name} = {default!r}{extra}")
    print("\nFormulations (Table 1 of the paper):")
    for name, cls in FORMULATIONS.items():
        options = ", ".join(f"{k}={v!r}" for k, v in cls.options.items())
        summary = (cls.__doc__ or "").strip().splitlines()[0]
        print(f"  {name:<9} {options:<34} {summary}")
    return 0


Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[..., int]]


def _no_arguments(parser: argparse.ArgumentParser) -> None:
    del parser


def _commands() -> list[Command]:
    """(name and help, argument builder, handler) of each sub-command."""
    commands: list[Command] = [("envs: list environments, formulations and options",
                                _no_arguments, _envs_command)]
    return commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mintime",
        description="Goal-reaching RL with minimum-time task specifications: -1 reward per "
        "step, the episode ends at the goal, the time limit is a solution parameter.",
    )
    parser.add_argument("--version", action="version", version=f"mintime {mintime.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for title, add_arguments, handler in _commands():
        name, help_text = title.split(": ", 1)
        command = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(command)
        command.set_defaults(handler=handler)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.handler(args) or 0)
    except (UserError, ValueError, FileNotFoundError) as error:
        print(f"mintime {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
