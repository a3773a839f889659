"""A sweep's figures: iou_vs_p.png (IoU against merge ratio per group), loss_curves.png and, for a sweep of one
numeric key, iou_vs_KEY.png (IoU against the swept value), each with its sidecar."""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

from matplotlib import colormaps
from matplotlib.figure import Figure

from come_distill.common.cli import parse_group
from come_distill.evaluation.metrics import iou_key
from come_distill.evaluation.scorers import scorer_label
from come_distill.evaluation.plots import Panel, save_figure
from come_distill.sweep.aggregate import Entry, aggregate, variants
from come_distill.sweep.curves import LOSS_TAG, SMOOTHING_SHARE, ema, ema_weight, loss_curve
from come_distill.sweep.grid import Run

__all__ = ["numeric_key", "plot_iou_vs_p", "plot_iou_vs_value", "plot_loss_curves", "value_figure_name"]

SEGMENTS = "test segments"
"""What a one-seed variant's bars are over (MergeMaskIoU's interval)."""
BASELINE_MARKERS = ("x", "s", "^", "v", "d", "*", "P", "h", "X", "<", ">")
BASELINE_LINESTYLES = ("--", ":", "-.")
BASELINE_COLOURS = colormaps["Dark2"]
"""Baselines are thin non-solid lines without bars (the variants: solid, with bars), each its own colour (8, a palette
apart from the variants'), marker (11) and line style (3): any two of the first 24 differ in two of the three."""


def baseline_style(j: int) -> dict[str, object]:
    """The colour, marker and line style of the `j`-th baseline of a figure."""
    return {"color": BASELINE_COLOURS(j % BASELINE_COLOURS.N),
            "marker": BASELINE_MARKERS[j % len(BASELINE_MARKERS)],
            "linestyle": BASELINE_LINESTYLES[j % len(BASELINE_LINESTYLES)]}


def bars_caption(overs: set[str]) -> str:
    """What the variants' error bars are over (``aggregate``'s: their seeds, or a one-seed variant's test segments)."""
    seeds = sorted(over for over in overs if over != SEGMENTS)
    if not seeds:
        over = "the test segments (one seed)"
    else:
        over = " or ".join(seeds) + (" (a one-seed variant: over its test segments)" if SEGMENTS in overs else "")
    return (f"Bars: 95% interval (Student t, clipped to [0, 1]) over {over}; baselines: one evaluation of the test "
            "split, no bars")


def _save(fig: Figure, panels: list[Panel], path: Path, title: str, **notes: str) -> None:
    """The PNG under `title` and its sidecar of what each panel was given (and `notes`, e.g. the bars' caption)."""
    fig.suptitle(title)
    save_figure(fig, path, {"title": title, **notes, "panels": [panel.to_json() for panel in panels]})


def plot_iou_vs_p(
    path: Path,
    title: str,
    entries: list[Entry],
    baselines: dict[str, dict[str, dict[str, float]]],
    groups: list[str],
    ratios: tuple[float, ...],
) -> None:
    """IoU against merge ratio, one panel per group (smallest group first): a line per variant with 95% interval bars
    (over its seeds; one seed: over its test segments, as the caption under the panels says), each baseline its own
    non-solid line style, marker and colour."""
    groups = sorted(groups, key=parse_group)
    fig = Figure(figsize=(6.5 * len(groups) + 2.5, 4.8), layout="constrained")  # room for the caption below
    axes = fig.subplots(1, len(groups), squeeze=False, sharey=True)
    panels = [Panel(ax) for ax in axes[0]]
    keys = [iou_key(p) for p in ratios]
    overs = set()
    for panel, group in zip(panels, groups):
        for i, (variant, es) in enumerate(variants(entries, group).items()):
            cells, over = aggregate([e.metrics for e in es], ratios)
            over = over.removesuffix(" (t)")
            overs.add(over)
            points = [cells[k] for k in keys]
            panel.errorbar(
                ratios,
                [c.mean for c in points],
                [c.span()[0] for c in points],
                [c.span()[1] for c in points],
                label=f"{variant} (n={len(es)})",
                meta={"bars_over": over},
                color=f"C{i % 10}",
                marker="o",
                markersize=3,
                capsize=3,
            )
        for j, (label, by_group) in enumerate(baselines.items()):
            panel.plot(ratios, [by_group[group][k] for k in keys], label=f"baseline: {label}", markersize=4,
                       linewidth=1.0, **baseline_style(j))
        panel.set(title=f"group {group}", xlabel="merge ratio p", ylim=(0.0, 1.05))
        panel.ax.grid(alpha=0.3)
    panels[0].set(ylabel="merge-mask IoU with the teacher (test)")
    handles, labels = axes[0][-1].get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i].startswith("baseline: "))  # variants first
    axes[0][-1].legend(
        [handles[i] for i in order],
        [labels[i] for i in order],
        loc="center left",
        bbox_to_anchor=(1.02, 0.5),
        fontsize="small",
    )
    caption = bars_caption(overs)
    fig.supxlabel(caption, fontsize="small")
    _save(fig, panels, path, title, bars=caption)


def plot_loss_curves(path: Path, title: str, runs: list[Run]) -> None:
    """train/loss against step, a line per variant (mean over its seeds), a panel per loss, each run's curve smoothed
    by a debiased EMA of a window sized to the run (`curves.ema_weight`: 5% of its points, at most TensorBoard's 0.99).

    The raw mean curve is drawn faintly behind each smoothed one (unlabelled), so the EMA's lag never hides
    where the loss ended."""
    losses = list(dict.fromkeys(run.settings["loss"] for run in runs))
    fig = Figure(figsize=(6.5 * len(losses) + 2.5, 4.8))
    axes = fig.subplots(1, len(losses), squeeze=False)
    panels = [Panel(ax) for ax in axes[0]]
    names = list(dict.fromkeys(run.variant for run in runs))
    for panel, loss in zip(panels, losses):
        for variant in names:
            raw, smoothed = [], []
            for run in runs:
                if run.variant == variant and run.settings["loss"] == loss:
                    curve = dict(sorted(loss_curve(run.dir).items()))
                    raw.append(curve)
                    smoothed.append(dict(zip(curve, ema(list(curve.values()), ema_weight(len(curve))))))
            steps = sorted(set.intersection(*(set(s) for s in smoothed))) if smoothed else []
            if steps:
                colour = f"C{names.index(variant) % 10}"
                panel.plot(steps, [statistics.fmean(c[step] for c in raw) for step in steps], color=colour,
                           alpha=0.25, linewidth=0.8)
                mean = [statistics.fmean(s[step] for s in smoothed) for step in steps]
                panel.plot(steps, mean, color=colour, label=f"{variant} (n={len(smoothed)})")
        panel.set(title=f"loss {loss}", xlabel="step",
                  ylabel=f"{LOSS_TAG} (debiased EMA, window {SMOOTHING_SHARE:.0%} of each run)")
        panel.ax.grid(alpha=0.3)
        panel.ax.legend(loc="upper right", fontsize="small")
    _save(fig, panels, path, title)


def numeric_key(grid: dict[str, list[Any]]) -> str | None:
    """The grid's one key when it is the only one and has three or more numeric values (a scaling sweep), else None."""
    if len(grid) != 1:
        return None
    (key, values), = grid.items()
    try:
        numbers = {float(v) for v in values if not isinstance(v, bool)}
    except (TypeError, ValueError):
        return None
    return key if len(numbers) >= 3 and len(numbers) == len(values) else None


def value_figure_name(key: str) -> str:
    """`iou_vs_train_fraction.png` for `data.train_fraction`: the figure of IoU against a swept key."""
    return f"iou_vs_{key.rsplit('.', 1)[-1]}.png"


def plot_iou_vs_value(
    path: Path,
    title: str,
    entries: list[Entry],
    baselines: dict[str, dict[str, dict[str, float]]],
    key: str,
    groups: list[str],
    ratios: tuple[float, ...],
) -> None:
    """IoU against the value of the one swept key, a panel per group: mean IoU, IoU at the lowest ratio and at 0.5
    (where swept), each with 95% interval bars as in iou_vs_p, and the random baseline's value of each as a dashed
    line of its colour. A log axis when the values are positive and span 8x or more (fractions, step counts)."""
    groups = sorted(groups, key=parse_group)
    shown = {iou_key(p): f"IoU@{p:g}" for p in dict.fromkeys([min(ratios), *(r for r in ratios if r == 0.5)])}
    shown["iou_mean"] = "mean IoU"
    fig = Figure(figsize=(6.5 * len(groups) + 2.5, 4.8), layout="constrained")
    axes = fig.subplots(1, len(groups), squeeze=False, sharey=True)
    panels = [Panel(ax) for ax in axes[0]]
    random = baselines.get(scorer_label("random"))
    overs = set()
    for panel, group in zip(panels, groups):
        points = sorted((float(es[0].run.values[key]), es) for es in variants(entries, group).values())
        xs = [x for x, _ in points]
        cells = [aggregate([e.metrics for e in es], ratios) for _, es in points]
        overs.update(over.removesuffix(" (t)") for _, over in cells)
        for i, name in enumerate(shown):
            column = [c[name] for c, _ in cells]
            panel.errorbar(xs, [c.mean for c in column], [c.span()[0] for c in column], [c.span()[1] for c in column],
                           label=shown[name], meta={"metric": name}, color=f"C{i}", marker="o", capsize=3)
            if random is not None:
                panel.reference(f"random scores ({shown[name]})", y=random[group][name], legend=True,
                                color=f"C{i}", linestyle="--", linewidth=0.9)
        if xs and min(xs) > 0 and max(xs) >= 8 * min(xs):
            panel.ax.set_xscale("log")
            panel.ax.set_xticks(xs, [f"{x:g}" for x in xs])
            panel.ax.minorticks_off()
        panel.set(title=f"group {group}", xlabel=key, ylim=(0.0, 1.05))
        panel.ax.grid(alpha=0.3)
    panels[0].set(ylabel="merge-mask IoU with the teacher (test)")
    handles, labels = axes[0][-1].get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i].startswith("random scores"))  # the variant's first
    axes[0][-1].legend([handles[i] for i in order], [labels[i] for i in order], loc="center left",
                       bbox_to_anchor=(1.02, 0.5), fontsize="small")
    caption = bars_caption(overs)
    fig.supxlabel(caption, fontsize="small")
    _save(fig, panels, path, title, bars=caption)
