"""The progress bar of long runs (Rich), shared by every training command."""

from __future__ import annotations

import time


class ProgressBar:
    """Done / total, the rate since the first update (the first chunk includes compiling,
    so it is left out) and the latest value of a metric. Use as a context manager."""

    def __init__(self, total: int, unit: str = "steps", value_label: str = "eval"):
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn)

        self.progress = Progress(
            TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(),
            TextColumn(f"{{task.fields[rate]}} {unit}/s"),
            TextColumn(f"{value_label} {{task.fields[value]}}"), TimeElapsedColumn())
        self.task = self.progress.add_task("train", total=total, rate="-",
                                           value="(compiling)")
        self.first = None  # (done, time) at the first update

    def __enter__(self):
        self.progress.start()
        return self

    def update(self, done: int, value: float) -> None:
        now = time.perf_counter()
        if self.first is None:
            self.first = (done, now)
            rate = "-"
        else:
            rate = f"{(done - self.first[0]) / max(now - self.first[1], 1e-9):,.0f}"
        self.progress.update(self.task, completed=done, rate=rate, value=f"{value:.4g}")

    def __exit__(self, *exc):
        self.progress.stop()
        return False
