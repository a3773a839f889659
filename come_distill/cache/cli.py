"""`come-cache`: build, resume or verify a feature cache, with a progress bar and a closing summary."""

from __future__ import annotations

import sys
from argparse import HelpFormatter
from dataclasses import fields
from pathlib import Path

from jsonargparse import ActionConfigFile, ArgumentParser, Namespace
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from come_distill.cache.builder import BuildConfig, BuildSummary, build_cache, plan_build, plan_segments
from come_distill.cache.options import field_default, flag_name
from come_distill.cache.plan import CachePlan
from come_distill.cache.reader import Cache
from come_distill.cache.remote import is_url, upload_cache
from come_distill.common.errors import DEBUG_FLAG, run_command

__all__ = ["build_with_progress", "main", "print_plan", "report"]


def _parser() -> ArgumentParser:
    """`come-cache`'s flags: its own, then one per `BuildConfig` field (its dest, default and help from there)."""
    p = ArgumentParser(
        prog="come-cache", formatter_class=HelpFormatter,
        description="Run a frozen teacher over image sequences once and cache mid-layer patch features "
        "and patch-pooled confidence for distillation (schema come-cache/1).",
    )
    p.add_argument("--config", action=ActionConfigFile,
                   help="a YAML file of BuildConfig fields (data, out, layers, shard_bytes, ...); "
                   "later flags override it")
    p.add_argument("--verify", metavar="DIR|URL", help="check every shard of an existing cache and exit")
    p.add_argument("--plan", action="store_true",
                   help="print the segments, frames, bytes and free space the build would take, and exit")
    p.add_argument("--stage", type=Path, metavar="DIR",
                   help="with --out URL: build in this local directory (resumable), then upload it")
    p.add_argument("--upload", nargs=2, metavar=("DIR", "URL"),
                   help="upload a finished local cache (shards, then manifest.json) and exit")
    for f in fields(BuildConfig):
        if "cli" not in f.metadata:
            continue
        options = dict(f.metadata["cli"]["options"])
        if options.get("action") != "store_true" and "choices" not in options:
            options.setdefault("metavar", flag_name(f).removeprefix("--").replace("-", "_").upper())
        default = field_default(f)
        if isinstance(default, tuple):  # jsonargparse fills a list default in place
            default = list(default)
        p.add_argument(flag_name(f), dest=f.name, default=default, help=f.metadata["cli"]["help"], **options)
    return p


def _verify(root: str, console: Console) -> int:
    cache = Cache(root)
    bad = cache.verify_all()
    shards = sum(len(cache.shards(s)) for s in cache.manifest["splits"])
    if not bad:
        console.print(f"[green]ok[/green]: {shards} shards of {root} match their manifest checksums")
        return 0
    for shard, reason in bad:
        console.print(f"[red]bad[/red] {shard.name}: {reason}")
    console.print(f"{len(bad)} of {shards} shards are bad; delete those files and re-run the same come-cache command: "
                  "it rebuilds the segments of missing shards")
    return 1


def print_plan(plan: CachePlan, console: Console) -> None:
    """The plan's lines, whole (paths are neither wrapped nor read as markup)."""
    for line in plan.lines():
        console.print(line, soft_wrap=True, markup=False, highlight=False)


def _destination(args: Namespace, parser: ArgumentParser) -> tuple[Path, str | None]:
    """Where the cache is built, and the URL it is uploaded to afterwards (None for a local --out)."""
    if not is_url(args.out):
        return Path(args.out), None
    if args.stage is None:
        parser.error(
            f"--out {args.out} is a URL: come-cache builds in a local directory (resume and locks need one); "
            f"add --stage DIR to build there and upload at the end, or build with --out DIR and run "
            f"`come-cache --upload DIR {args.out}`; then train with --data.cache_dir {args.out}"
        )
    if args.world_size > 1:
        parser.error(f"--out URL under torchrun: build with --out DIR on a shared disk, then, once every rank "
                     f"has finished, `come-cache --upload DIR {args.out}`")
    return args.stage, args.out


def _upload(local: Path, url: str, console: Console) -> int:
    sent, kept = upload_cache(local, url)
    console.print(f"uploaded {local} to {url}: {sent} shard(s) sent, {kept} already there, manifest.json last",
                  soft_wrap=True, markup=False, highlight=False)
    return 0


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


def _main(argv: list[str]) -> int:
    """Parse `argv`, then verify, upload or build."""
    parser = _parser()
    parser.add_argument(DEBUG_FLAG, action="store_true", help="show the traceback of an error")
    args = parser.parse_args(argv)
    console = Console(stderr=True)
    if args.verify:
        return _verify(args.verify, console)
    if args.upload:
        return _upload(Path(args.upload[0]), args.upload[1], console)
    if args.data is None or args.out is None:
        parser.error("--data and --out are required to build a cache (or use --verify DIR)")
    out, url = _destination(args, parser)
    cfg = BuildConfig(**{f.name: args[f.name] for f in fields(BuildConfig) if "cli" in f.metadata} | {"out": out})
    if args.plan:
        cfg.check()
        print_plan(plan_build(cfg, *plan_segments(cfg)), console)
        return 0
    summary = build_with_progress(cfg, console)
    report(summary, cfg.out, console)
    return _upload(cfg.out, url, console) if url else 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 failed verification, 2 bad input)."""
    return run_command("come-cache", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
