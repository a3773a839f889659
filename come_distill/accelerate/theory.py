"""The FLOPs merging should save, from the packed token counts alone.

Model: a transformer block on n tokens costs ``a * n`` in its linear layers (a = 2 x the multiply-adds of
every ``nn.Linear`` in it per token: qkv, proj, MLP) plus ``4 * C * sum(s_i^2)`` in attention, over its
attention segments s_i (``QK^T`` and ``AV``, 2 * C FLOPs each per query-key pair; a frame block's segments
are its frames, a global block's the whole sequence). Norms, merging and splitting count nothing (as in
``FlopCounterMode``). The blocks after the merge point see the packed lengths of ``run_merged``
(``packed_lengths``, special tokens included) instead of the dense ones; everything else (the encoder
up to layer L, the heads on split tokens) is unchanged. So::

    theory = dense FLOPs - sum over merged blocks (dense block - merged block) + the scorer's FLOPs
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from come_distill.accelerate.cost import count_flops
from come_distill.backbones import Pi3Teacher, Teacher, VGGTTeacher

__all__ = ["MERGED_BLOCKS", "block_flops", "merged_blocks", "theoretical_flops"]

Scope = str  # "frame" (attention within each frame) or "global" (across the segment)
Merged = list[tuple[nn.Module, Scope, int]]  # block, scope, its specials minus those counted in packed_lengths


def _vggt(teacher: Teacher, layer: int) -> Merged:
    model = teacher.model
    aggregator, encoder = model.aggregator, model.aggregator.patch_embed
    last = max(model.head_modules(("depth",))["depth"].intermediate_layer_idx)  # the runtime stops there too
    offset = encoder.num_prefix_tokens - aggregator.patch_start_idx
    return [(block, "frame", offset) for block in encoder.blocks[layer:]] + [
        (block, kind, 0) for kind, _, block in aggregator.schedule(last)
    ]


def _pi3(teacher: Teacher, layer: int) -> Merged:
    model = teacher.model
    offset = model.encoder.num_prefix_tokens - model.config.num_register_tokens
    return [(block, "frame", offset) for block in model.encoder.blocks[layer:]] + [
        (block, model.attention_kind(i), 0) for i, block in enumerate(model.decoder)
    ]


MERGED_BLOCKS: dict[type, Callable[[Teacher, int], Merged]] = {VGGTTeacher: _vggt, Pi3Teacher: _pi3}
"""Per teacher class: the blocks the merging runtime runs on packed tokens after encoder layer L (as
``come_distill.merging.teachers`` does), their attention scope and special-token offset."""


def merged_blocks(teacher: Teacher, layer: int) -> Merged:
    """The blocks of ``teacher`` that run merged when merging after ``layer``."""
    for kind, blocks in MERGED_BLOCKS.items():
        if isinstance(teacher, kind):
            return blocks(teacher, layer)
    raise ValueError(f"no FLOP model for {type(teacher).__name__}; add its merged blocks to MERGED_BLOCKS")


def block_flops(block: nn.Module, lengths: Tensor, scope: Scope) -> float:
    """The model's FLOPs of ``block`` on frames of ``lengths`` [B, S] tokens each."""
    linear = 2 * sum(m.in_features * m.out_features for m in block.modules() if isinstance(m, nn.Linear))
    dim = block.attn.qkv.out_features // 3
    lengths = lengths.double()
    segments = lengths.flatten() if scope == "frame" else lengths.sum(dim=-1)
    return float(linear * lengths.sum() + 4 * dim * (segments**2).sum())


def theoretical_flops(
    teacher: Teacher, layer: int, dense: object, merged: object, dense_flops: int, scorer: Callable[[Tensor], Tensor]
) -> float:
    """Merged FLOPs by the model above: the counted dense FLOPs with the merged blocks at the packed lengths.

    NaN for a teacher with no entry in :data:`MERGED_BLOCKS` (the counted FLOPs are still reported).
    """
    if not any(isinstance(teacher, kind) for kind in MERGED_BLOCKS):
        return math.nan
    dense_lengths = torch.as_tensor(dense.packed_lengths).reshape(merged.features.shape[:2])
    packed = torch.as_tensor(merged.packed_lengths).reshape(merged.features.shape[:2])
    saved = sum(block_flops(b, dense_lengths + o, s) - block_flops(b, packed + o, s)
                for b, s, o in merged_blocks(teacher, layer))
    return dense_flops - saved + count_flops(lambda: scorer(merged.features))
