"""Merge masks: which g_h x g_w patch groups of a segment Co-Me merges at ratio p, and their IoU."""

from __future__ import annotations

import math
from fractions import Fraction

import torch
from torch import Tensor

MERGE_RATIOS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""The merge ratios p that the evaluation reports."""


def group_scores(scores: Tensor, group: tuple[int, int] = (3, 3)) -> Tensor:
    """[B, S, h, w] -> [B, S, h // g_h, w // g_w] mean score per group; bottom/right remainders form no group."""
    gh, gw = group
    b, s, h, w = scores.shape
    rows, cols = h // gh, w // gw
    blocks = scores[..., : rows * gh, : cols * gw].reshape(b, s, rows, gh, cols, gw)
    return blocks.mean(dim=(3, 5))


def merge_count(p: float, num_groups: int) -> int:
    """k = round(p * M), rounding half up on the decimal value of p (0.5 * 5 -> 3, 0.7 * 5 -> 4).

    Exact rational arithmetic on ``str(p)`` avoids both Python's round-half-to-even and the binary
    error of p * M (0.7 * 5 is 3.4999999999999996 in floating point).
    """
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"merge ratio must be in [0, 1], got {p}")
    return math.floor(Fraction(str(p)) * num_groups + Fraction(1, 2))


def merge_mask(scores: Tensor, p: float, group: tuple[int, int] = (3, 3)) -> Tensor:
    """bool [B, S, gh, gw]: the k = round(p * M) lowest-scoring of the M = S*gh*gw groups of each segment.

    Ties go by flat (frame, row, column) index, lower first: a stable ascending sort.
    """
    grouped = group_scores(scores, group)
    flat = grouped.flatten(1)
    k = merge_count(p, flat.shape[1])
    lowest = flat.argsort(dim=1, stable=True)[:, :k]
    mask = torch.zeros_like(flat, dtype=torch.bool).scatter_(1, lowest, True)
    return mask.reshape(grouped.shape)


def iou(a: Tensor, b: Tensor) -> Tensor:
    """Per segment |a ∩ b| / |a ∪ b| of two bool masks [B, ...] -> float [B]; two empty masks give 1."""
    a, b = a.flatten(1), b.flatten(1)
    inter = (a & b).sum(dim=1)
    union = (a | b).sum(dim=1)
    return torch.where(union > 0, inter / union.clamp_min(1), 1.0)


def expand_mask_to_patches(mask: Tensor, grid: tuple[int, int], group: tuple[int, int] = (3, 3)) -> Tensor:
    """bool [B, S, gh, gw] group mask -> bool [B, S, h, w] patch mask (remainder patches False), for drawing."""
    gh, gw = group
    h, w = grid
    patches = mask.repeat_interleave(gh, dim=-2).repeat_interleave(gw, dim=-1)
    out = mask.new_zeros((*mask.shape[:-2], h, w))
    out[..., : patches.shape[-2], : patches.shape[-1]] = patches
    return out
