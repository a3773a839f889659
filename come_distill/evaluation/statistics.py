"""The project's one 95% interval: Student t over independent units (segments, seeds), clipped to the metric's range.

MergeMaskIoU (over test segments), the sweep summary (over seeds) and the sweep figures all call `t_interval`, so
an IoU's interval never leaves [0, 1] and every table and error bar means the same thing.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

Z_95 = 1.959963984540054
"""Two-sided 95% quantile of the standard normal distribution."""

T_975 = {
    1: 12.706205, 2: 4.302653, 3: 3.182446, 4: 2.776445, 5: 2.570582, 6: 2.446912, 7: 2.364624, 8: 2.306004,
    9: 2.262157, 10: 2.228139, 11: 2.200985, 12: 2.178813, 13: 2.160369, 14: 2.144787, 15: 2.131450,
    16: 2.119905, 17: 2.109816, 18: 2.100922, 19: 2.093024, 20: 2.085963, 21: 2.079614, 22: 2.073873,
    23: 2.068658, 24: 2.063899, 25: 2.059539, 26: 2.055529, 27: 2.051831, 28: 2.048407, 29: 2.045230,
    30: 2.042272,
}
"""0.975 quantile of Student's t by degrees of freedom (scipy.stats.t.ppf, 6 decimals)."""

UNIT_RANGE = (0.0, 1.0)
"""Where an IoU lies."""


def t_975(df: int) -> float:
    """0.975 quantile of Student's t: the table to 30 degrees of freedom, a Cornish-Fisher expansion beyond."""
    if df < 1:
        raise ValueError(f"Student's t needs at least 1 degree of freedom, got {df}")
    if df in T_975:
        return T_975[df]
    z = Z_95
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def t_interval(values: Tensor, bounds: tuple[float, float] = UNIT_RANGE) -> tuple[Tensor, Tensor, Tensor]:
    """Mean over dim 0 and its 95% interval, mean ± t_{0.975, n-1} · s / √n (sample s), clipped to `bounds`.

    One value (n = 1) has a zero-width interval: there is no spread to estimate.
    """
    if values.shape[0] == 0:
        raise ValueError("an interval needs at least one value")
    n = values.shape[0]
    mean = values.mean(dim=0)
    half = t_975(n - 1) * values.std(dim=0) / math.sqrt(n) if n > 1 else torch.zeros_like(mean)
    low, high = bounds
    return mean, (mean - half).clamp(low, high), (mean + half).clamp(low, high)
