"""`come-sweep`: ablation grids of `come-train` runs, baselines, result tables and figures (docs/sweeps.md).

come-sweep [run] --config C --grid KEY=V1,V2 ... [--seeds 0 1 2] [--out DIR] [--jobs N] [--dry-run]
           [--eval-grid model.group=2x2,3x3] [--ratios 0.2 ...] [--sweep SPEC] [--downstream]
           [come-train overrides ...]
(C and SPEC: a path or a shipped name: --config tiny, --sweep sweeps/loss)
come-sweep evaluate --sweep DIR [--group 2x2 3x3 4x4] [--ratios ...] [--downstream]
come-sweep baselines --cache DIR [--split test] [--layer L] [--target depth] [--group 3x3] [--scorers ...] [--out DIR]
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from come_distill.cache.manifest import MANIFEST
from come_distill.cache.reader import Cache
from come_distill.common import cli
from come_distill.common.cli import format_group, parse_group
from come_distill.common.configs import resolve_config
from come_distill.common.errors import run_command
from come_distill.common.paths import check_output, inside
from come_distill.evaluation.evaluate import evaluate_baselines
from come_distill.evaluation.tables import format_table
from come_distill.merge.rule import MERGE_RATIOS
from come_distill.sweep.aggregate import Entry, aggregate
from come_distill.sweep.downstream import add_downstream
from come_distill.sweep.grid import (
    GROUP_KEY,
    Run,
    SweepError,
    SweepSpec,
    check_runs,
    expand,
    load_spec,
    parse_grid,
)
from come_distill.sweep.options import BaselinesOptions, EvaluateOptions, RunOptions
from come_distill.sweep.plots import numeric_key, plot_iou_vs_p, plot_iou_vs_value, plot_loss_curves, value_figure_name
from come_distill.sweep.report import write_results_csv, write_summary
from come_distill.sweep.runner import LOG, CacheIdentities, Outcome, command, execute, plan, stale_reason
from come_distill.sweep.scoring import SPLIT, baseline_rows, run_metrics
from come_distill.sweep.worker import read_result

__all__ = ["main"]

SWEEP_FILE = "sweep.json"
"""The sweep's plan (spec and runs with their settings), written before any run starts."""


def _parser(prog: str, **kwargs: Any) -> cli.CommandParser:
    """A come-sweep parser: two-line refusals, and no abbreviated flags (any flag it does not know is an override
    passed to every run, so `--out` must not be taken for `--output_dir`)."""
    return cli.CommandParser(prog=prog, allow_abbrev=False, **kwargs)


def check_out(out: Path, runs: list[Run]) -> None:
    """Refuse a sweep folder that is or lies inside a run's cache or the frames that cache was built from, or
    whose runs folder holds one: the sweep writes its tables into the one and removes unfinished (sets aside
    stale) runs' folders in the other, which must never be a user's cache or data. A cache elsewhere inside the
    sweep folder is only read, so it may stay there. Checked before anything is written (a dry run too)."""
    for cache_dir in dict.fromkeys(run.settings.get("cache_dir") for run in runs):
        if cache_dir is None:  # a run that records no cache reads none
            continue
        inputs = {"data.cache_dir": cache_dir}
        if (Path(cache_dir) / MANIFEST).is_file():
            inputs["the frames of data.cache_dir"] = Cache(cache_dir).settings.source.get("root")
        check_output(out, "--out", inputs, nested=inputs)
        for cleaned in dict.fromkeys(run.dir.parent for run in runs):
            check_output(cleaned, "--out", inputs)


def _eval_groups(entries: list[str]) -> list[tuple[int, int]]:
    """`--eval-grid model.group=2x2,3x3` entries -> groups."""
    groups = []
    for key, values in parse_grid(entries).items():
        if key != GROUP_KEY:
            raise SweepError(f"--eval-grid takes only {GROUP_KEY} (merge ratios: --ratios), not {key!r}")
        groups += [parse_group(v) for v in values]
    return groups


def _title(out: Path, settings: list[dict[str, Any]], grid: dict[str, list[str]], seeds: list[Any]) -> str:
    """`sweep NAME: KEY in {a, b} x ..., N seeds; cache X (backbone B, cached layers [...])`: what was swept first,
    then the caches of the finished runs."""
    swept = " x ".join(f"{key} in {{{', '.join(map(str, values))}}}" for key, values in grid.items())
    count = len(seeds or [0])
    caches = []
    for cache_dir in dict.fromkeys(s["cache_dir"] for s in settings):
        cache = Cache(cache_dir)
        root = cache.root
        shown = root.relative_to(Path.cwd()) if isinstance(root, Path) and root.is_relative_to(Path.cwd()) else root
        caches.append(f"cache {shown} (backbone {cache.backbone.get('name', 'unknown')}, cached layers {cache.layers})")
    return f"sweep {out.name}: {swept or 'one configuration'}, {count} seed{'s' * (count != 1)}; " + "; ".join(caches)


def _console_table(
    entries: list[Entry], baselines: dict[str, dict[str, dict[str, float]]], group: str, ratios: tuple[float, ...]
) -> str:
    """format_table of the variants' means over seeds and the baselines at one group."""
    by_variant: dict[str, list[dict[str, float]]] = {}
    for e in entries:
        if e.group == group:
            by_variant.setdefault(e.run.variant, []).append(e.metrics)
    rows = {v: {k: c.mean for k, c in aggregate(ms, ratios)[0].items()} for v, ms in by_variant.items()}
    rows.update({f"baseline: {label}": by_group[group] for label, by_group in baselines.items()})
    return format_table(rows, ratios)


def report_sweep(out: Path, spec: dict[str, Any], outcomes: list[Outcome]) -> int:
    """Evaluate at every group, add the baselines and write every output; 1 when a run did not finish.

    `spec["downstream"]`: also each run through come-accelerate at p = 0.5 (sweep/downstream.py).
    """
    finished = [o for o in outcomes if o.result is not None]
    failed = [o for o in outcomes if o.result is None]
    settings = [o.run.settings for o in finished]
    groups = list(dict.fromkeys([*(tuple(s["group"]) for s in settings), *map(tuple, spec["eval_groups"])]))
    ratios = tuple(spec["ratios"] or (settings[0]["merge_ratios"] if settings else MERGE_RATIOS))
    entries = [
        Entry(o.run, format_group(g), run_metrics(o.run, o.result, g, ratios), o.result)
        for o in finished
        for g in groups
    ]
    write_results_csv(out / "results.csv", entries, failed, list(spec["grid"]), ratios)
    outputs = ["results.csv", "summary.md", "iou_vs_p.png", "loss_curves.png"]
    if finished:
        baselines = baseline_rows(settings, groups, ratios, out / "baselines.json")
        title = _title(out, settings, spec["grid"], spec.get("seeds") or [])
        names = [format_group(g) for g in groups]
        write_summary(out / "summary.md", title, entries, baselines, failed, names, ratios)
        plot_iou_vs_p(out / "iou_vs_p.png", title, entries, baselines, names, ratios)
        plot_loss_curves(out / "loss_curves.png", title, [o.run for o in finished])
        if key := numeric_key(spec["grid"]):
            outputs.append(value_figure_name(key))
            plot_iou_vs_value(out / outputs[-1], title, entries, baselines, key, names, ratios)
        if spec.get("downstream"):
            add_downstream(out, entries)
        for name in names:
            print(f"\n{title}, group {name}, {SPLIT} split (means)\n{_console_table(entries, baselines, name, ratios)}")
    print(
        f"\n{len(finished)} runs finished, {len(failed)} failed; outputs in {out}/ "
        f"({', '.join(outputs)})"
    )
    for o in failed:
        print(f"  FAILED {o.run.name}: {o.message} (log: {o.log})")
    return 1 if failed else 0


def _run(argv: list[str]) -> int:
    """`come-sweep [run]`: check every grid point, run what is not finished, report."""
    p = _parser(
        "come-sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Any other option (e.g. --trainer.max_steps 100) is passed to every run.",
    )
    cli.add_flags(p, RunOptions)
    cli.add_debug(p)
    parsed, overrides = p.parse_known_args(cli.upgrade_argv(argv, RunOptions))
    args = cli.settings_from(RunOptions, parsed)
    spec = load_spec(resolve_config(args.sweep)) if args.sweep else SweepSpec()
    spec.config = args.config or spec.config
    spec.grid.update(parse_grid(args.grid))
    spec.seeds = list(args.seeds) if args.seeds else spec.seeds
    spec.overrides += overrides
    spec.eval_groups = _eval_groups(args.eval_grid) or spec.eval_groups
    spec.ratios = args.ratios or spec.ratios
    out = args.out or spec.out or Path("sweeps", Path(spec.config or "sweep").stem)
    runs = check_runs(expand(spec, out), list(spec.grid))
    check_out(out, runs)
    if args.dry_run:
        print("\n".join(shlex.join(command(run)) for run in runs))
        return 0
    todo, finished = plan(runs)
    print(f"{len(runs)} runs: {len(finished)} finished before (skipped), {len(todo)} to run, {args.jobs} at a time")
    out.mkdir(parents=True, exist_ok=True)
    saved = {"grid": spec.grid, "seeds": spec.seeds, "eval_groups": spec.eval_groups, "ratios": spec.ratios,
             "downstream": args.downstream}
    (out / SWEEP_FILE).write_text(json.dumps({"spec": saved, "runs": [r.to_json() for r in runs]}, indent=1))
    outcomes = {o.run.name: o for o in [*finished, *execute(todo, args.jobs)]}
    return report_sweep(out, saved, [outcomes[run.name] for run in runs])


def _evaluate(argv: list[str]) -> int:
    """`come-sweep evaluate`: evaluate a sweep's finished runs at more groups / ratios and rewrite its outputs."""
    p = _parser("come-sweep evaluate", description=_evaluate.__doc__)
    cli.add_flags(p, EvaluateOptions)
    cli.add_debug(p)
    args = cli.settings_from(EvaluateOptions, p.parse_args(cli.upgrade_argv(argv, EvaluateOptions)))
    path = args.sweep / SWEEP_FILE
    if not path.is_file():
        raise SweepError(f"{args.sweep} is not a sweep directory (no {SWEEP_FILE})")
    saved = json.loads(path.read_text())
    spec = saved["spec"]
    new = [list(g) for g in args.group or ()]
    spec["eval_groups"] = [list(g) for g in dict.fromkeys(map(tuple, [*spec["eval_groups"], *new]))]
    spec["ratios"] = args.ratios or spec["ratios"]
    spec["downstream"] = args.downstream or spec.get("downstream", False)  # once measured, kept in every report
    recorded = [Run.from_json(run) for run in saved["runs"]]
    for run in recorded:  # names read from a file, and folders to read and write
        inside(args.sweep / "runs", run.name, "run folder", path, nested=True)
    # sweep.json's folders are relative to where the sweep ran: each run is read under the sweep given here
    runs = [replace(run, dir=args.sweep / "runs" / run.name) for run in recorded]
    check_out(args.sweep, runs)
    path.write_text(json.dumps(saved, indent=1))
    outcomes, caches = [], CacheIdentities()
    for run, before in zip(runs, recorded):
        result = read_result(run.dir, before.dir)
        stale = None if result is None else stale_reason(run, result, caches)
        if result is None or stale is not None:  # a stale run's numbers are not those of its settings: not reported
            message = "not finished" if result is None else f"{stale[1]}; re-run the sweep (come-sweep run)"
            outcomes.append(Outcome(run, "failed", None, run.dir / LOG, message))
        else:
            outcomes.append(Outcome(run, "skipped", result, run.dir / LOG))
    return report_sweep(args.sweep, spec, outcomes)


def _baselines(argv: list[str]) -> int:
    """`come-sweep baselines`: the training-free baselines on one split of a cache."""
    p = _parser("come-sweep baselines", description=_baselines.__doc__)
    cli.add_flags(p, BaselinesOptions)
    cli.add_debug(p)
    args = cli.settings_from(BaselinesOptions, p.parse_args(cli.upgrade_argv(argv, BaselinesOptions)))
    rows = evaluate_baselines(args.cache, args.split, args.layer, args.target, args.ratios, args.group, args.seed,
                              args.scorers)
    table = format_table(rows, args.ratios)
    print(table)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "baselines.md").write_text(table + "\n")
        with (args.out / "baselines.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, ["baseline", "split", "group", *next(iter(rows.values()))])
            writer.writeheader()
            writer.writerows({"baseline": n, "split": args.split, "group": format_group(args.group), **m}
                             for n, m in rows.items())
    return 0


COMMANDS = {"run": _run, "evaluate": _evaluate, "baselines": _baselines}


def main(argv: list[str] | None = None) -> int:
    """Entry point of `come-sweep`; 0 when every run finished, 1 when one failed, 2 on a bad sweep."""
    argv = list(sys.argv[1:] if argv is None else argv)
    name = argv.pop(0) if argv and argv[0] in COMMANDS else "run"
    return run_command("come-sweep", COMMANDS[name], argv)  # a SweepError, CacheError, ...: a message, exit 2


if __name__ == "__main__":
    sys.exit(main())
