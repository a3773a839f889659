"""The project's one 95% interval: Student t over independent units (segments, seeds), clipped to the metric's range.

MergeMaskIoU (over test segments), the sweep summary (over seeds) and the sweep figures all call `t_interval`, so
an IoU's interval never leaves [0, 1] and every table and error bar means the same thing.
"""

from __future__ import annotations

import math

import torch
from scipy import stats
from torch import Tensor

Z_95 = float(stats.norm.ppf(0.975))
"""Two-sided 95% quantile of the standard normal distribution (1.959964)."""

UNIT_RANGE = (0.0, 1.0)
"""Where an IoU lies."""


def t_975(df: int) -> float:
    """0.975 quantile of Student's t with `df` degrees of freedom, exact (scipy.stats.t), for any df."""
    if df < 1:
        raise ValueError(f"Student's t needs at least 1 degree of freedom, got {df}")
    return float(stats.t.ppf(0.975, df))


def half_width(std: float | Tensor, n: int) -> float | Tensor:
    """The 95% half-width of a mean of ``n`` (two or more) values of sample standard deviation ``std``:
    t_{0.975, n-1} · std / √n, unclipped (a float or elementwise over a tensor of deviations)."""
    return t_975(n - 1) * std / math.sqrt(n)


def t_interval(values: Tensor, bounds: tuple[float, float] = UNIT_RANGE) -> tuple[Tensor, Tensor, Tensor]:
    """Mean over dim 0 and its 95% interval, mean ± t_{0.975, n-1} · s / √n (sample s), clipped to `bounds`.

    One value (n = 1) has a zero-width interval: there is no spread to estimate.
    """
    if values.shape[0] == 0:
        raise ValueError("an interval needs at least one value")
    n = values.shape[0]
    mean = values.mean(dim=0)
    half = half_width(values.std(dim=0), n) if n > 1 else torch.zeros_like(mean)
    low, high = bounds
    return mean, (mean - half).clamp(low, high), (mean + half).clamp(low, high)
