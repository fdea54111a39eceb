"""The live progress bar of `mintime train` (rich), and its quiet stand-in."""

from __future__ import annotations

import time
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

REFRESH_SECONDS = 0.25


class ProgressBar:
    """Steps, episodes, recent return and success rate, steps/s and ETA."""

    def __init__(self, total: int, start: int, quiet: bool) -> None:
        self.quiet = quiet
        self._last = 0.0
        if quiet:
            return
        self._progress = Progress(
            TextColumn("[bold]step[/] {task.completed:,.0f}/{task.total:,.0f}"),
            BarColumn(),
            TextColumn("{task.fields[text]}"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self._task = self._progress.add_task("train", total=total, completed=start, text="")
        self._progress.start()

    def update(self, step: int, stats: dict[str, Any], force: bool = False) -> None:
        if self.quiet:
            return
        now = time.perf_counter()
        if not force and now - self._last < REFRESH_SECONDS:
            return
        self._last = now
        ret, success = stats.get("return_mean"), stats.get("success_rate")
        text = (
            f"episodes {stats['episodes']:,}  "
            f"return {'-' if ret is None else f'{ret:.1f}'}  "
            f"success {'-' if success is None else f'{success:.0%}'}  "
            f"{stats['steps_per_second']:,.0f} steps/s"
        )
        self._progress.update(self._task, completed=step, text=text)

    def close(self) -> None:
        if not self.quiet:
            self._progress.stop()
