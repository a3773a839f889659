"""`come-cache`: build, resume or verify a feature cache, with a progress bar and a closing summary."""

from __future__ import annotations

import sys
from argparse import HelpFormatter
from pathlib import Path

from jsonargparse import ActionConfigFile, ArgumentParser, Namespace
from rich.console import Console

from come_distill.cache.builder import BuildConfig, plan_build
from come_distill.cache.progress import build_with_progress, print_plan, report
from come_distill.cache.reader import Cache
from come_distill.cache.remote import TIMEOUT_ENV, Remote, is_url, remote_timeout, upload_cache
from come_distill.common import cli
from come_distill.common.errors import run_command
from come_distill.common.paths import check_output
from come_distill.sources.segments import plan_segments

__all__ = ["build_with_progress", "main", "print_plan", "report"]


class _Parser(cli.TwoLineErrors, ArgumentParser):
    """jsonargparse's parser (for --config) with the commands' two-line refusals."""


def _parser() -> ArgumentParser:
    """`come-cache`'s flags: its own, then one per `BuildConfig` field (its dest, default and help from there)."""
    p = _Parser(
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
    p.add_argument("--remote-timeout", metavar="SECONDS",  # checked by remote_timeout, with its message
                   help=f"give up a remote read or write after this long without data "
                   f"(default ${TIMEOUT_ENV}, else 60)")
    cli.add_flags(p, BuildConfig, optional=("data", "out"))  # --verify and --upload need neither
    return p


def _verify(root: str, console: Console, timeout: float | None) -> int:
    cache = Cache(root, timeout)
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


def _destination(args: Namespace, parser: ArgumentParser) -> tuple[Path, str | None]:
    """Where the cache is built, and the URL it is uploaded to afterwards (None for a local --out)."""
    if not is_url(args.out):
        if args.stage is not None:
            parser.error(f"--stage is for a URL --out (it is built there, then uploaded); --out {args.out} is a "
                         "local folder, built in place: drop --stage")
        return Path(str(args.out).removeprefix("file://")), None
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


def _check_target(local: Path, url: str, timeout: float, flags: tuple[str, str]) -> None:
    """Refuse an upload URL whose backend is missing, or that names `local` itself, a folder in it or around it
    (`flags`: how the command line named the two)."""
    target = Remote(url, timeout).local_root
    if target is not None:
        check_output(target, flags[1], {flags[0]: local})


def _upload(local: Path, url: str, console: Console, timeout: float) -> int:
    sent, kept = upload_cache(local, url, timeout)
    console.print(f"uploaded {local} to {url}: {sent} shard(s) sent, {kept} already there, manifest.json last",
                  soft_wrap=True, markup=False, highlight=False)
    return 0


def _main(argv: list[str]) -> int:
    """Parse `argv`, then verify, upload or build."""
    parser = _parser()
    cli.add_debug(parser)
    args = parser.parse_args(argv)
    console = Console(stderr=True)
    timeout = remote_timeout(args.remote_timeout)
    if args.verify:
        return _verify(args.verify, console, timeout)
    if args.upload:
        local, url = Path(args.upload[0]), args.upload[1]
        _check_target(local, url, timeout, ("--upload DIR", "--upload URL"))
        return _upload(local, url, console, timeout)
    if args.data is None or args.out is None:
        parser.error("--data and --out are required to build a cache (or use --verify DIR)")
    out, url = _destination(args, parser)
    cfg = cli.settings_from(BuildConfig, args, out=out)
    if url:
        _check_target(out, url, timeout, ("--stage", "--out"))
    if args.plan:
        cfg.check()
        print_plan(plan_build(cfg, *plan_segments(cfg.segment_plan)), console)
        return 0
    summary = build_with_progress(cfg, console)
    report(summary, cfg.out, console)
    return _upload(cfg.out, url, console, timeout) if url else 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 failed verification, 2 bad input)."""
    return run_command("come-cache", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
