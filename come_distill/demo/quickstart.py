"""`come-quickstart`: generated TartanAir-layout scenes -> come-cache (vggt-tiny-synthetic) -> come-train -> IoUs."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from rich.console import Console

from come_distill.cache.builder import BuildConfig
from come_distill.cache.progress import build_with_progress, report
from come_distill.common.cli import CommandParser, count
from come_distill.common.configs import resolve_config
from come_distill.common.errors import DEBUG_FLAG, UsageError, run_command
from come_distill.common.files import write_atomic
from come_distill.demo.synthetic import ENV_NAMES
from come_distill.demo.synthetic.dataset import GENERATED, generate_once
from come_distill.evaluation.evaluate import evaluate_baselines
from come_distill.evaluation.tables import format_table
from come_distill.training.fit import fit_then_test

__all__ = ["main"]

LAYER = 4  # of the tiny preset's 6 encoder blocks: a middle layer, as 15 of 24 is for VGGT-1B
DEFAULT_CONFIG = "tiny"  # the shipped configs/tiny.yaml, found in a wheel as in the checkout
SEGMENT_LENGTH = 8
THREADS = 2
"""CPU threads of every stage, whatever the machine has: the README's figures were made with 2, and a fixed count
keeps the order of the float reductions a thread count could change (1 and 2 threads give the same table)."""
MARK = ".come-quickstart"
"""The file that marks a folder as come-quickstart's --out: a folder holding anything without it is not its own."""
WRITES = ("tartanair", ".tartanair.partial", "cache", "runs", "results.md")
"""What it writes into --out (a folder of only these, with generated scenes, is an earlier quick start's)."""


def claim(out: Path) -> None:
    """Make ``out`` the quick start's folder, or refuse one that holds what it did not write (a user's own files or
    dataset, which its cache, runs and results would mix with): only a new or empty folder, one it marked, or one
    an earlier quick start made before the mark (only its own names, its scenes complete) is taken."""
    if (out / MARK).is_file():
        return
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; come-quickstart writes a folder there: give another --out")
    held = sorted(p.name for p in out.iterdir()) if out.exists() else []
    earlier = (out / "tartanair" / GENERATED).is_file() and set(held) <= set(WRITES)
    if held and not earlier:
        raise UsageError(
            f"--out {out} holds files come-quickstart did not write ({', '.join(held[:3])}{', ...' if held[3:] else ''}"
            f") and no {MARK}; it writes {', '.join(WRITES[::2])} there: give a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / MARK, "come-quickstart's working folder (generated scenes, cache, runs, results.md)\n")


def _main(argv: list[str]) -> int:
    """Run the whole pipeline on the embedded default; every stage resumes if run again."""
    p = CommandParser(prog="come-quickstart", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("quickstart"), help="working directory (default quickstart/)")
    p.add_argument("--config", default=DEFAULT_CONFIG,
                   help="come-train config for the CPU run: a YAML path or a shipped config's name (default: tiny)")
    p.add_argument("--envs", type=count(1), default=4, help=f"generated environments (1 to {len(ENV_NAMES)})")
    p.add_argument("--trajectories", type=count(1), default=3, help="trajectories per environment")
    p.add_argument("--frames", type=count(SEGMENT_LENGTH), default=32,
                   help=f"frames per trajectory (at least a segment, {SEGMENT_LENGTH})")
    p.add_argument(DEBUG_FLAG, action="store_true", help="show the traceback of an error")
    args = p.parse_args(argv)
    if args.envs > len(ENV_NAMES):
        p.error(f"argument --envs: at most {len(ENV_NAMES)} environments, got {args.envs}")
    try:
        args.config = resolve_config(args.config)
    except FileNotFoundError as e:
        p.error(str(e))
    claim(args.out)
    previous = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        return _pipeline(args)
    finally:
        torch.set_num_threads(previous)  # a caller in the same process (a test) keeps its own count


def _pipeline(args: argparse.Namespace) -> int:
    """Scenes, cache, fit then test, baselines: the table printed and written to results.md."""
    console = Console()
    data, cache = args.out / "tartanair", args.out / "cache"

    console.rule(f"1/4 TartanAir-layout scenes in {data}")
    if not generate_once(data, envs=ENV_NAMES[: args.envs], trajectories_per_env=args.trajectories,
                         frames=args.frames, size=(480, 640), difficulties=("Easy",), seed=0):
        console.print("already generated with these options")
    console.rule("2/4 come-cache --model vggt-tiny-synthetic")
    cfg = BuildConfig(data=data, out=cache, model="vggt-tiny-synthetic", layers=(LAYER,), segment_length=SEGMENT_LENGTH,
                      batch_size=2, workers=2, shard_bytes=64 << 20)
    report(build_with_progress(cfg, console), cache, console)

    console.rule(f"3/4 come-train fit --config {args.config}, then test its best checkpoint")
    run = fit_then_test(["--config", str(args.config), "--data.cache_dir", str(cache),
                         "--trainer.default_root_dir", str(args.out / "runs")])

    console.rule("4/4 test split: trained predictor vs baselines")
    rows = {"predictor (trained)": run.metrics}
    rows.update(evaluate_baselines(cache, split="test", layer=LAYER))
    table = format_table(rows)
    (args.out / "results.md").write_text(table + "\n")
    console.print(table, soft_wrap=True)
    console.print(f"best checkpoint: {run.best_checkpoint}\ntable written to {args.out / 'results.md'}", soft_wrap=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; an error it expects (bad input, no checkpoint) is two lines on stderr and exit 2."""
    return run_command("come-quickstart", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
