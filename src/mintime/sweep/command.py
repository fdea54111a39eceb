"""`mintime sweep SWEEP.yaml`: its flags, the run, and the final table."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from mintime.errors import UserError
from mintime.sweep.scheduler import SweepResult, plural, run_sweep
from mintime.sweep.spec import load_sweep

if TYPE_CHECKING:
    import argparse


def format_table(result: SweepResult) -> str:
    """The final report: counts, then one line per run (its error, if any)."""
    counts = result.counts()
    lines = [f"sweep {result.out}: {plural(len(result.runs), 'run')}: "
             + ", ".join(f"{n} {s}" for s, n in counts.items())]
    width = max([len(r.name) for r in result.runs] + [4])
    for r in result.runs:
        wall = "" if r.wall_time is None else f"{r.wall_time:,.0f} s"
        line = f"  {r.name:<{width}}  {r.status:<11} {wall:>9}"
        lines.append(f"{line}  {r.error}" if r.error else line.rstrip())
    if result.stacks:
        width = max(len(stack.name) for stack in result.stacks)
        lines.append("stacks:")
        lines += [f"  {stack.name:<{width}}  {stack.describe()}" for stack in result.stacks]
    lines.append(f"status: {result.out / 'sweep.csv'}; runs: {result.out / 'runs'}/"
                 + (f"; errors: {result.out / 'errors'}/" if result.failed else ""))
    if result.stopped_by:
        lines.append(f"stopped by {result.stopped_by}; run the same command again to continue")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `mintime sweep`. Values are checked by `command` (one-line errors, status 2)."""
    parser.add_argument("spec", metavar="SWEEP.yaml",
                        help="base config and grid (see docs/sweeps.md)")
    parser.add_argument("--out", metavar="DIR",
                        help="the sweep directory (default: runs/sweep-NAME, NAME the file's); "
                        "rerun the same command to continue a sweep")
    parser.add_argument("--backend", default="local", metavar="local|ray",
                        help="local: a process per run on this machine; ray: a Ray task per "
                        "run (default: %(default)s)")
    parser.add_argument("--workers", default=None, metavar="N",
                        help="runs (with --batched: stacks) at once (default: the CPU cores; "
                        "with --address, the Ray cluster's CPUs)")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="the Ray cluster to join (auto: the one `ray start` made here); "
                        "default: a local Ray instance")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    add_stack_arguments(parser)


def add_stack_arguments(parser: argparse.ArgumentParser) -> None:
    """--batched, --max-stack, --device: of `mintime sweep` and `mintime reproduce`."""
    parser.add_argument("--batched", action="store_true",
                        help="train the runs that differ only in seed as one stacked learner "
                        "in one process (sync runs of vector-observation tasks; others run "
                        "one at a time, with a warning)")
    parser.add_argument("--max-stack", default=None, metavar="N",
                        help="--batched: at most N seeds per stack (default: all of a group)")
    parser.add_argument("--device", default=None, metavar="cpu|cuda|auto",
                        help="every run's device (config device; default: the sweep file's)")


def positive(flag: str, text: str | None) -> int | None:
    """A flag's positive integer (None when not given); UserError otherwise."""
    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"{flag} must be a positive integer, got {text!r}") from None
    if value < 1:
        raise UserError(f"{flag} must be a positive integer, got {text!r}")
    return value


def command(args: argparse.Namespace) -> int:
    """`mintime sweep`: run the sweep, print the table; 0 all done, 1 a run failed."""
    workers = positive("--workers", args.workers)
    max_stack = positive("--max-stack", args.max_stack)
    spec = load_sweep(args.spec)
    out = args.out or f"runs/sweep-{Path(args.spec).stem}"
    result = run_sweep(spec, out, backend=args.backend, workers=workers, address=args.address,
                       quiet=args.quiet, batched=args.batched, max_stack=max_stack,
                       device=args.device)
    print(format_table(result))
    return result.exit_status()
