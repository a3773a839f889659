"""Figures of a come-accelerate run: error against speedup (the paper's trade-off figure) and a few frames.

Plain matplotlib Figures rendered by Agg (no pyplot state); the builders return the Figure, which the command
saves with `evaluation.plots.save_figure`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from torch import Tensor

__all__ = ["ERROR_KEY", "FrameView", "X_AXES", "error_vs_speedup", "frames_figure"]

ERROR_KEY = "vs_dense_l1_all"
"""The y of the trade-off figure: L1 of the merged depth against the dense depth, all valid pixels."""

X_AXES = {
    "speedup": ("wall-time speedup (dense / merged)", lambda row: row["speedup"]),
    "flop_speedup": ("FLOP speedup (dense / merged FLOPs)", lambda row: 1.0 / row["flop_ratio"]),
}
"""The panels' x: wall-time speedup and the FLOP speedup of FlopCounterMode."""


def error_vs_speedup(rows: Sequence[Mapping[str, Any]], error: str = ERROR_KEY) -> Figure:
    """Per group a panel for each of :data:`X_AXES`: one curve per scorer over p (error bars: 95% interval)."""
    groups = list(dict.fromkeys(r["group"] for r in rows))
    scorers = list(dict.fromkeys(r["scorer"] for r in rows))
    fig = Figure(figsize=(5.5 * len(X_AXES) + 2.5, 4.2 * len(groups)))
    axes = fig.subplots(len(groups), len(X_AXES), squeeze=False)
    for ax_row, group in zip(axes, groups):
        for ax, (label, x_of) in zip(ax_row, X_AXES.values()):
            for i, scorer in enumerate(scorers):
                mine = (r for r in rows if r["group"] == group and r["scorer"] == scorer)
                curve = sorted(mine, key=lambda r: r["p"])
                xs, ys = [x_of(r) for r in curve], [r[error] for r in curve]
                err = [0.0 if not math.isfinite(r[f"{error}_ci"]) else r[f"{error}_ci"] for r in curve]
                ax.errorbar(xs, ys, yerr=err, label=scorer, color=f"C{i % 10}", marker="o", markersize=4, capsize=2)
                for r, x, y in zip(curve, xs, ys):
                    ax.annotate(f"{r['p']:g}", (x, y), textcoords="offset points", xytext=(3, 3), fontsize=6,
                                color=f"C{i % 10}")
            ax.set(title=f"group {group}", xlabel=label, ylabel=f"depth L1 vs dense, all pixels ({error})")
            ax.grid(alpha=0.3)
    axes[0][-1].legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize="small", title="scorer (p marked)")
    fig.suptitle("merged depth error against speedup")
    return fig


@dataclass
class FrameView:
    """What frames.png shows of one segment: frames, the dense depth, and per scorer its merge and merged depth."""

    key: str
    p: float
    images: Tensor  # [F, 3, H, W] in [0, 1]
    dense_depth: Tensor  # [F, H, W]
    masks: dict[str, Tensor]  # scorer -> bool [F, h, w] merged patches
    depths: dict[str, Tensor]  # scorer -> [F, H, W]


def _overlay(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The image with merged patches dimmed and tinted red."""
    h, w = mask.shape
    big = mask.repeat(image.shape[0] // h, 0).repeat(image.shape[1] // w, 1)[..., None]
    tint = np.array([1.0, 0.2, 0.2])
    return np.where(big, 0.45 * image + 0.35 * tint, image).clip(0, 1)


def frames_figure(view: FrameView) -> Figure:
    """Two rows a frame: the image and each scorer's merge mask; the dense depth and each scorer's merged depth."""
    scorers = list(view.masks)
    frames = view.images.shape[0]
    fig = Figure(figsize=(1.9 * (1 + len(scorers)), 3.9 * frames))
    axes = fig.subplots(2 * frames, 1 + len(scorers), squeeze=False)
    for f in range(frames):
        image = view.images[f].permute(1, 2, 0).float().numpy()
        dense = view.dense_depth[f].float().numpy()
        low, high = np.percentile(dense, [2, 98])
        top, bottom = axes[2 * f], axes[2 * f + 1]
        top[0].imshow(image)
        top[0].set_title(f"frame {f}", fontsize=7)
        bottom[0].imshow(dense, cmap="turbo", vmin=low, vmax=high)
        bottom[0].set_title("dense depth", fontsize=7)
        for j, scorer in enumerate(scorers, 1):
            mask = view.masks[scorer][f].numpy()
            top[j].imshow(_overlay(image, mask))
            top[j].set_title(f"{scorer}: {mask.mean():.0%} merged", fontsize=7)
            bottom[j].imshow(view.depths[scorer][f].float().numpy(), cmap="turbo", vmin=low, vmax=high)
            bottom[j].set_title(f"{scorer}: merged depth", fontsize=7)
    for ax in axes.flat:
        ax.set_axis_off()
    fig.suptitle(f"{view.key}, p = {view.p:g} (red: merged patches)", fontsize=9)
    return fig
