"""A cache build on the console: the plan, a progress bar with frames/s and ETA, and the closing summary."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from come_distill.cache.builder import BuildConfig, BuildSummary, build_cache
from come_distill.cache.plan import CachePlan

__all__ = ["build_with_progress", "print_plan", "report"]


def print_plan(plan: CachePlan, console: Console) -> None:
    """The plan's lines, whole (paths are neither wrapped nor read as markup)."""
    for line in plan.lines():
        console.print(line, soft_wrap=True, markup=False, highlight=False)


def build_with_progress(cfg: BuildConfig, console: Console) -> BuildSummary:
    """`build_cache` under a rich progress bar with frames/s and ETA; the plan is printed first."""
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]:.2f} frames/s"), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("segments", total=None, rate=0.0)

        def progress(done: int, total: int, key: str) -> None:
            elapsed = bar.tasks[task].elapsed or 1e-9
            bar.update(task, completed=done, total=total, rate=done * cfg.segment_length / elapsed)

        return build_cache(cfg, progress, on_plan=lambda plan: print_plan(plan, console))


def report(summary: BuildSummary, out: Path, console: Console) -> None:
    """The closing summary: segments written, resumed and skipped (with reasons), shards, bytes, speed."""
    table = Table(title=f"come-cache: {out}", show_header=False)
    rate = summary.frames / summary.seconds if summary.seconds else 0.0
    table.add_row("segments written now", str(summary.written))
    table.add_row("segments already cached (resumed)", str(summary.resumed))
    table.add_row("segments skipped", str(len(summary.skipped)))
    table.add_row("shards", str(summary.shards))
    table.add_row("bytes", f"{summary.bytes:,}")
    table.add_row("frames/s", f"{rate:.2f}")
    table.add_row("complete", "yes" if summary.complete else "no")
    console.print(table)
    # whole lines, as written: paths are neither wrapped nor read as rich markup (a folder may be named "[x]")
    lines = [f"  skipped {item['key']}: {item['reason']}" for item in summary.skipped]
    lines += [f"  not read twice: {line}" for line in summary.not_followed]
    lines += [f"  rebuilt shard {line}" for line in summary.repaired]
    for line in lines:
        console.print(line, soft_wrap=True, markup=False, highlight=False)
