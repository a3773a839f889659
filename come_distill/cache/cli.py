"""`come-cache`: build, resume or verify a feature cache, with a progress bar and a closing summary."""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from come_distill.cache.format import FEATURE_DTYPES, FORMATS, TARGETS
from come_distill.cache.reader import Cache
from come_distill.cache.remote import is_url, upload_cache
from come_distill.common.errors import DEBUG_FLAG, run_command
from come_distill.cache.builder import BuildConfig, BuildSummary, build_cache, default_workers, plan_build, plan_segments
from come_distill.cache.plan import CachePlan

__all__ = ["build_with_progress", "main", "parse_size", "print_plan", "report"]

_UNITS = {"": 1, "B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30}


def parse_size(text: str) -> int:
    """'1GB', '512MiB' or a plain number of bytes."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([A-Za-z]*)\s*", text)
    if not match or match.group(2).upper() not in _UNITS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size such as 1GB, 512MiB or 1000000")
    return int(float(match.group(1)) * _UNITS[match.group(2).upper()])


def _image_size(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"(\d+)(?:[x,](\d+))?", text)
    if not match:
        raise argparse.ArgumentTypeError(f"{text!r} is not an image size such as 518 or 294x518 (HxW)")
    h = int(match.group(1))
    return h, int(match.group(2) or h)


def _count(low: int) -> Callable[[str], int]:
    """An argparse type: a whole number of at least `low`."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value
    return parse


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="come-cache",
        description="Run a frozen teacher over image sequences once and cache mid-layer patch features "
        "and patch-pooled confidence for distillation (schema come-cache/1).",
    )
    p.add_argument("--verify", metavar="DIR|URL", help="check every shard of an existing cache and exit")
    p.add_argument("--plan", action="store_true",
                   help="print the segments, frames, bytes and free space the build would take, and exit")
    p.add_argument("--ignore-space", action="store_true", help="build even when --out lacks the planned room")
    p.add_argument("--model", default="vggt", help="teacher preset (vggt, vggt-tiny, ...); default vggt")
    p.add_argument("--checkpoint", help="weights: a local model.pt/model.safetensors or a Hugging Face repo id")
    p.add_argument("--layer", type=int, nargs="+", default=[15], help="encoder layer(s), 1-based; default 15")
    p.add_argument("--target", nargs="+", default=["depth"], choices=TARGETS, help="confidence target(s)")
    p.add_argument("--data", type=Path, help="dataset root (TartanAir v1, v2 or a folder of sequences)")
    p.add_argument("--layout", choices=["tartanair_v1", "tartanair_v2", "folders"], help="override detection")
    p.add_argument("--camera", help="TartanAir camera (v1: left, right; v2: lcam_front, ...)")
    p.add_argument("--out", help="cache directory to create or resume; a URL (s3://...) needs --stage")
    p.add_argument("--stage", type=Path, metavar="DIR",
                   help="with --out URL: build in this local directory (resumable), then upload it")
    p.add_argument("--upload", nargs=2, metavar=("DIR", "URL"),
                   help="upload a finished local cache (shards, then manifest.json) and exit")
    p.add_argument("--format", default="wds", choices=sorted(FORMATS), help="webdataset tar or HDF5 shards")
    p.add_argument("--shard-size", type=parse_size, default=parse_size("1GB"), help="bytes per shard (1GB)")
    p.add_argument("--feature-dtype", default="float16", choices=FEATURE_DTYPES)
    p.add_argument("--device", default="auto", help="auto (this rank's GPU, else CPU), cpu, cuda, cuda:1, ...")
    p.add_argument("--batch-size", type=_count(1), default=1, help="segments per teacher forward pass")
    p.add_argument("--workers", type=_count(0), default=default_workers(),
                   help="DataLoader workers decoding images (default 4, at most the usable CPUs)")
    p.add_argument("--segment-length", type=_count(1), default=32, help="frames per segment (S)")
    p.add_argument("--frame-step", type=_count(1), default=1, help="take every n-th frame")
    p.add_argument("--image-size", type=_image_size, help="HxW (multiples of the patch size); default the model's")
    p.add_argument("--split", type=float, nargs=3, default=[0.8, 0.1, 0.1], metavar=("TRAIN", "VAL", "TEST"),
                   help="fractions of trajectories per split")
    p.add_argument("--val-envs", nargs="*", default=[], help="environments for validation (instead of --split)")
    p.add_argument("--test-envs", nargs="*", default=[], help="environments for test (instead of --split)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split and of --max-segments")
    p.add_argument("--max-segments", type=_count(0), help="at most this many segments per split")
    p.add_argument("--strict", action="store_true", help="stop on an unreadable image instead of skipping")
    p.add_argument("--rank", type=int, default=int(os.environ.get("RANK", 0)), help="this process (torchrun sets it)")
    p.add_argument("--world-size", type=int, default=int(os.environ.get("WORLD_SIZE", 1)), help="processes")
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


def _destination(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[Path, str | None]:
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
    """Parse `argv`, then verify or build."""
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
    cfg = BuildConfig(
        data=args.data, out=out, model=args.model, checkpoint=args.checkpoint, layers=args.layer,
        targets=args.target, layout=args.layout, camera=args.camera, format=args.format,
        shard_bytes=args.shard_size, feature_dtype=args.feature_dtype, device=args.device,
        batch_size=args.batch_size, workers=args.workers, segment_length=args.segment_length,
        frame_step=args.frame_step, image_size=args.image_size, split=tuple(args.split),
        val_envs=args.val_envs, test_envs=args.test_envs, seed=args.seed, max_segments=args.max_segments,
        strict=args.strict, rank=args.rank, world_size=args.world_size, ignore_space=args.ignore_space,
    )
    if args.plan:
        cfg.check()
        print_plan(plan_build(cfg, plan_segments(cfg)[1]), console)
        return 0
    summary = build_with_progress(cfg, console)
    report(summary, cfg.out, console)
    return _upload(cfg.out, url, console) if url else 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 failed verification, 2 bad input)."""
    return run_command("come-cache", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
