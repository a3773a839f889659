"""A sweep's outputs: results.csv, summary.md (mean and 95% CI per variant), iou_vs_p.png and loss_curves.png.

Figures are plain matplotlib Figures (rendered by Agg; no pyplot state). Each has a sidecar JSON (same name,
.json) of what its axes hold, read back from the drawn artists.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.container import ErrorbarContainer
from matplotlib.figure import Figure
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from come_distill.evaluation.statistics import UNIT_RANGE, t_975, t_interval
from come_distill.training.loss_record import read_loss_records
from come_distill.sweep.grid import Run, parse_group
from come_distill.sweep.runner import LOG

__all__ = [
    "EMA_WEIGHT",
    "Cell",
    "Entry",
    "aggregate",
    "ema",
    "loss_curve",
    "tensorboard_curve",
    "plot_iou_vs_p",
    "plot_loss_curves",
    "t_975",
    "write_results_csv",
    "write_summary",
]

EMA_WEIGHT = 0.99
"""Smoothing of the loss curves, as TensorBoard's slider."""

LOSS_TAG = "train/loss"

SPEARMAN_RANGE = (-1.0, 1.0)

BASELINE_MARKERS = ("x", "s", "^", "v", "d", "*", "P", "h")
"""Baselines are dashed grey lines told apart by their markers."""


@dataclass(frozen=True)
class Entry:
    """A finished run's test metrics at one group size."""

    run: Run
    group: str
    metrics: dict[str, float]
    result: dict[str, Any]


@dataclass(frozen=True)
class Cell:
    """A mean and its 95% interval (None where there is none); clipped to the metric's range, so not symmetric."""

    mean: float
    low: float | None = None
    high: float | None = None

    def span(self) -> tuple[float, float]:
        """The interval's ends; the mean twice where there is no interval."""
        return (self.mean, self.mean) if self.low is None else (self.low, self.high)

    def __str__(self) -> str:
        return f"{self.mean:.3f}" if self.low is None else f"{self.mean:.3f} [{self.low:.3f}, {self.high:.3f}]"


def _metric_names(ratios: tuple[float, ...]) -> list[str]:
    """Metric keys of a row: IoU at each ratio, mean IoU, Spearman."""
    return [*(f"iou@{p:g}" for p in ratios), "iou_mean", "spearman"]


def aggregate(metrics: list[dict[str, float]], ratios: tuple[float, ...]) -> tuple[dict[str, Cell], str]:
    """Cells of a variant (or baseline) and what its interval is over, both by `intervals.t_interval`.

    Two or more seeds: mean over seeds and its t interval across seeds (IoU clipped to [0, 1], Spearman to
    [-1, 1]). One: the interval over test segments that MergeMaskIoU reports (none for mean IoU and Spearman).
    """
    n = len(metrics)
    cells = {}
    for name in _metric_names(ratios):
        values = [m[name] for m in metrics]
        if n > 1:
            bounds = SPEARMAN_RANGE if name == "spearman" else UNIT_RANGE
            mean, low, high = (float(v) for v in t_interval(torch.tensor(values, dtype=torch.float64), bounds))
            cells[name] = Cell(mean, low, high)
        else:
            cells[name] = Cell(values[0], metrics[0].get(f"{name}_ci_low"), metrics[0].get(f"{name}_ci_high"))
    return cells, (f"{n} seeds (t)" if n > 1 else "test segments (t)")


def _variants(entries: list[Entry], group: str) -> dict[str, list[Entry]]:
    """Entries of one group by variant, in sweep order."""
    out: dict[str, list[Entry]] = {}
    for entry in entries:
        if entry.group == group:
            out.setdefault(entry.run.variant, []).append(entry)
    return out


def write_results_csv(
    path: Path, entries: list[Entry], failed: Iterable[Any], grid_keys: list[str], ratios: tuple[float, ...]
) -> None:
    """One row per finished run and group (and one per failed run, status `failed`, with its log)."""
    cis = [f"iou@{p:g}_ci_{side}" for p in ratios for side in ("low", "high")]
    head = [
        "run",
        "variant",
        *grid_keys,
        "seed",
        "group",
        "status",
        "steps",
        "best_checkpoint",
        *_metric_names(ratios),
        "wall_time_s",
        *cis,
        "log",
    ]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, head, restval="")
        writer.writeheader()
        for e in entries:
            writer.writerow(
                {
                    "run": e.run.name,
                    "variant": e.run.variant,
                    **e.run.values,
                    "seed": e.run.seed,
                    "group": e.group,
                    "status": "finished",
                    "steps": e.result["steps"],
                    "best_checkpoint": e.result["best_checkpoint"],
                    **{k: f"{e.metrics[k]:.6g}" for k in [*_metric_names(ratios), *cis]},
                    "wall_time_s": f"{e.result['wall_time_s']:.1f}",
                    "log": str(e.run.dir / LOG),
                }
            )
        for outcome in failed:
            run = outcome.run
            writer.writerow(
                {
                    "run": run.name,
                    "variant": run.variant,
                    **run.values,
                    "seed": run.seed,
                    "status": "failed",
                    "log": str(outcome.log),
                }
            )


def best_variant(entries: list[Entry], group: str, incomplete: Iterable[str] = ()) -> str | None:
    """The variant with the highest mean IoU (mean over seeds) at `group`; an `incomplete` variant is never it."""
    skip = set(incomplete)
    means = {v: statistics.fmean(e.metrics["iou_mean"] for e in es)
             for v, es in _variants(entries, group).items() if v not in skip}
    return max(means, key=means.get) if means else None


def write_summary(
    path: Path,
    title: str,
    entries: list[Entry],
    baselines: dict[str, dict[str, dict[str, float]]],
    failed: Iterable[Any],
    groups: list[str],
    ratios: tuple[float, ...],
) -> None:
    """summary.md: per group, one row per variant (mean [95% interval]) and the baselines; best marked."""
    head = ["variant", "runs", *(f"IoU@{p:g}" for p in ratios), "mean IoU", "Spearman", "CI over"]
    lines = [
        f"# {title}",
        "",
        (
            "Split `test`. Cells: mean [95% interval]: Student t (n-1 degrees of freedom), clipped to [0, 1] for "
            "IoU and [-1, 1] for Spearman. Over seeds where a variant has two or more seeds; otherwise over test "
            "segments (MergeMaskIoU's; no interval for mean IoU and Spearman). Best variant (highest mean "
            "IoU among those whose every seed finished): **bold** ★; a variant with unfinished seeds is marked "
            "*incomplete* and never best."
        ),
    ]
    failed = list(failed)
    unfinished = Counter(o.run.variant for o in failed)
    for group in groups:
        lines += ["", f"## group {group}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        best = best_variant(entries, group, unfinished)
        for variant, es in _variants(entries, group).items():
            cells, over = aggregate([e.metrics for e in es], ratios)
            name = f"**{variant}** ★" if variant == best else variant
            if unfinished[variant]:
                name += f" *incomplete: {len(es)} of {len(es) + unfinished[variant]} seeds*"
            lines.append("| " + " | ".join([name, str(len(es)), *map(str, cells.values()), over]) + " |")
        for label, by_group in baselines.items():
            cells, over = aggregate([by_group[group]], ratios)
            lines.append("| " + " | ".join([f"baseline: {label}", "–", *map(str, cells.values()), over]) + " |")
    if failed:
        lines += ["", "## failed runs", ""]
        lines += [f"- `{o.run.name}`: {o.message} (log: `{o.log}`)" for o in failed]
    path.write_text("\n".join(lines) + "\n")


def _legend_lines(ax: Axes) -> list[dict[str, Any]]:
    """What an axis's legend shows, read from the drawn artists: label, style, data and error bars."""
    lines = []
    for handle, label in zip(*ax.get_legend_handles_labels()):
        line = handle.lines[0] if isinstance(handle, ErrorbarContainer) else handle
        entry = {
            "label": label,
            "linestyle": line.get_linestyle(),
            "x": [float(x) for x in line.get_xdata()],
            "y": [float(y) for y in line.get_ydata()],
            "yerr": None,
        }
        if isinstance(handle, ErrorbarContainer) and handle.lines[2]:
            entry["yerr"] = [[float(s[0][1]), float(s[1][1])] for s in handle.lines[2][0].get_segments()]
        lines.append(entry)
    return lines


def _save(fig: Figure, path: Path, title: str) -> None:
    """Write the PNG and its sidecar JSON of the axes' legend lines."""
    fig.suptitle(title)
    panels = [
        {"title": ax.get_title(), "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(), "lines": _legend_lines(ax),
         "background": [{"x": [float(x) for x in line.get_xdata()], "y": [float(y) for y in line.get_ydata()]}
                        for line in ax.lines if (line.get_alpha() or 1.0) < 1.0]}  # the faint raw curves
        for ax in fig.axes
    ]
    fig.savefig(path, dpi=110, bbox_inches="tight")
    path.with_suffix(".json").write_text(json.dumps({"title": title, "panels": panels}, indent=1))


def plot_iou_vs_p(
    path: Path,
    title: str,
    entries: list[Entry],
    baselines: dict[str, dict[str, dict[str, float]]],
    groups: list[str],
    ratios: tuple[float, ...],
) -> None:
    """IoU against merge ratio, one panel per group (smallest group first): a line per variant with 95% interval bars,
    baselines dashed."""
    groups = sorted(groups, key=parse_group)
    fig = Figure(figsize=(6.5 * len(groups) + 2.5, 4.8))
    axes = fig.subplots(1, len(groups), squeeze=False, sharey=True)
    keys = [f"iou@{p:g}" for p in ratios]
    for ax, group in zip(axes[0], groups):
        for i, (variant, es) in enumerate(_variants(entries, group).items()):
            cells, _ = aggregate([e.metrics for e in es], ratios)
            points = [cells[k] for k in keys]
            ax.errorbar(
                ratios,
                [c.mean for c in points],
                yerr=[[c.mean - c.span()[0] for c in points], [c.span()[1] - c.mean for c in points]],
                label=f"{variant} (n={len(es)})",
                color=f"C{i % 10}",
                marker="o",
                markersize=3,
                capsize=3,
            )
        for j, (label, by_group) in enumerate(baselines.items()):
            ax.plot(
                ratios,
                [by_group[group][k] for k in keys],
                linestyle="--",
                color=colormaps["Greys"](0.4 + 0.5 * j / max(1, len(baselines) - 1)),
                marker=BASELINE_MARKERS[j % len(BASELINE_MARKERS)],
                markersize=4,
                label=f"baseline: {label}",
            )
        ax.set(title=f"group {group}", xlabel="merge ratio p", ylim=(0.0, 1.05))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("merge-mask IoU with the teacher (test)")
    handles, labels = axes[0][-1].get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i].startswith("baseline: "))  # variants first
    axes[0][-1].legend(
        [handles[i] for i in order],
        [labels[i] for i in order],
        loc="center left",
        bbox_to_anchor=(1.02, 0.5),
        fontsize="small",
    )
    _save(fig, path, title)


def ema(values: list[float], weight: float = EMA_WEIGHT) -> list[float]:
    """TensorBoard's smoothing: an exponential moving average debiased by 1 - weight^n (so it starts at the data)."""
    out, last = [], 0.0
    for n, value in enumerate(values, 1):
        last = weight * last + (1 - weight) * value
        out.append(last / (1 - weight**n))
    return out


def loss_curve(run_dir: Path) -> dict[int, float]:
    """{step: value} of the training loss: the run's logger-independent record (`train_loss.csv`, any logger),
    else, for runs made before it existed, its TensorBoard event files."""
    return read_loss_records(run_dir) or tensorboard_curve(run_dir, LOSS_TAG)


def tensorboard_curve(run_dir: Path, tag: str) -> dict[int, float]:
    """{step: value} of a scalar from a run's TensorBoard event files."""
    curve: dict[int, float] = {}
    for events in sorted(run_dir.rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags()["scalars"]:
            curve.update({e.step: e.value for e in acc.Scalars(tag)})
    return curve


def plot_loss_curves(path: Path, title: str, runs: list[Run]) -> None:
    """train/loss against step (EMA 0.99, debiased), a line per variant (mean over its seeds), a panel per loss.

    The raw mean curve is drawn faintly behind each smoothed one (unlabelled), so the EMA's lag never hides
    where the loss ended."""
    losses = list(dict.fromkeys(run.settings["loss"] for run in runs))
    fig = Figure(figsize=(6.5 * len(losses) + 2.5, 4.8))
    axes = fig.subplots(1, len(losses), squeeze=False)
    variants = list(dict.fromkeys(run.variant for run in runs))
    for ax, loss in zip(axes[0], losses):
        for variant in variants:
            raw, smoothed = [], []
            for run in runs:
                if run.variant == variant and run.settings["loss"] == loss:
                    curve = dict(sorted(loss_curve(run.dir).items()))
                    raw.append(curve)
                    smoothed.append(dict(zip(curve, ema(list(curve.values())))))
            steps = sorted(set.intersection(*(set(s) for s in smoothed))) if smoothed else []
            if steps:
                colour = f"C{variants.index(variant) % 10}"
                ax.plot(steps, [statistics.fmean(c[step] for c in raw) for step in steps], color=colour, alpha=0.25,
                        linewidth=0.8)
                mean = [statistics.fmean(s[step] for s in smoothed) for step in steps]
                ax.plot(steps, mean, color=colour, label=f"{variant} (n={len(smoothed)})")
        ax.set(title=f"loss {loss}", xlabel="step", ylabel=f"{LOSS_TAG} (EMA {EMA_WEIGHT}, debiased)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    _save(fig, path, title)
