"""Run a transformer block of the teachers on packed tokens.

Norms, MLP and layer scale act per token, so they run on the packed ``[P, C]`` as they are; only the
attention needs the segments. The block's own modules do all the work (``attn.heads`` / ``attn.output`` of
:class:`~come_distill.common.layers.Attention`), so any :class:`~come_distill.common.layers.Block`
(DINOv2 encoder, VGGT aggregator, Pi3 decoder, whatever MLP it has) runs merged unchanged.
"""

from __future__ import annotations

from torch import Tensor, nn

from come_distill.merging.attention import merged_attention
from come_distill.merging.tokens import MergedTokens

__all__ = ["run_block"]

_PARTS = ("norm1", "attn", "ls1", "norm2", "mlp", "ls2")


def run_block(
    block: nn.Module, merged: MergedTokens, pos: Tensor | None = None, *, bias: bool = True, backend: str = "auto"
) -> MergedTokens:
    """``block`` on ``merged`` (attention within its segments): the packed output, same layout and view.

    Args:
        block: A pre-norm block with ``norm1``, ``attn`` (``heads``, ``output``), ``ls1``, ``norm2``, ``mlp``, ``ls2``.
        merged: Packed input tokens ``[P, C]``.
        pos: Packed RoPE positions ``[P, 2]`` for a block whose attention uses RoPE.
        bias: Add the ``log(weight)`` bias to the attention logits.
        backend: Attention backend (see :func:`~come_distill.merging.attention.merged_attention`).
    """
    missing = [part for part in _PARTS if not hasattr(block, part)]
    if missing or not hasattr(block.attn, "heads") or not hasattr(block.attn, "output"):
        raise TypeError(
            f"{type(block).__name__} is not a pre-norm block the merged runtime can run (it needs "
            f"{', '.join(_PARTS)} and attn.heads/attn.output); missing: {', '.join(missing) or 'attn.heads/output'}"
        )
    x = merged.tokens
    q, k, v = (t[0].transpose(0, 1) for t in block.attn.heads(block.norm1(x)[None], None if pos is None else pos[None]))
    attended = merged_attention(q, k, v, merged, bias=bias, backend=backend)
    x = x + block.ls1(block.attn.output(attended.transpose(0, 1)[None])[0])
    x = x + block.ls2(block.mlp(block.norm2(x)))
    return merged.with_tokens(x)
