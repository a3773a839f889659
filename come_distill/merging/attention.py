"""Attention over packed tokens: within segments (frames or sequences), with the per-key bias log(weight).

A merged token stands for G originals; adding log(G) to its logit as a key makes it weigh in the softmax as
its G tokens would (Co-Me's attention bias correction; the reference: ``naive_jagged_attention_with_bias``).
Backends: ``scaled_dot_product_attention`` once per segment (the CPU default: no padding, so no wasted
FLOPs), SDPA once on segments padded to the longest, and FlexAttention with a document mask (the CUDA
default). Segments of one length are a plain batch for one SDPA call; where nothing is merged or dropped,
SDPA runs on the tokens in their original order, so ratio 0 gives the dense model bit for bit.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

if TYPE_CHECKING:
    from come_distill.merging.tokens import MergedTokens

__all__ = ["BACKENDS", "Segments", "merged_attention", "resolve_backend"]

#: Attention backends: ``auto`` (``flex`` on CUDA with Triton, ``padded`` on CUDA without, ``sdpa`` elsewhere),
#: ``sdpa`` (one SDPA call per segment), ``padded`` (one SDPA call on padded segments), ``flex`` (FlexAttention).
BACKENDS = ("auto", "sdpa", "padded", "flex")


class Segments:
    """Contiguous segments of the packed sequence that attend only among themselves, with what each backend
    needs built once and reused by every block: padding index, key bias, document ids, block mask.

    Args:
        offsets: int64 ``[n + 1]`` segment boundaries.
        weights: float32 ``[P]`` weight of every packed token.
        unit_weights: Whether every weight is 1 (no bias can apply).
    """

    def __init__(self, offsets: Tensor, weights: Tensor, unit_weights: bool) -> None:
        self.offsets = offsets
        self.weights = weights
        self.unit_weights = unit_weights
        self.bounds: tuple[int, ...] = tuple(offsets.tolist())
        self.lengths = tuple(stop - start for start, stop in zip(self.bounds[:-1], self.bounds[1:]))
        self.equal = len(set(self.lengths)) <= 1
        self.longest = max(self.lengths, default=0)
        self._padding: tuple[Tensor, Tensor] | None = None
        self._masks: dict[tuple[bool, torch.dtype], Tensor | None] = {}
        self._log_weights: dict[torch.dtype, Tensor] = {}
        self._block_masks: dict[str, object] = {}

    def padding(self) -> tuple[Tensor, Tensor]:
        """``(index [n, L], slots [P])``: packed position of every padded slot (0 where padding), and the flat
        slot ``[n * L]`` of every packed token; ``L`` is the longest segment."""
        if self._padding is None:
            slots = torch.arange(self.longest, device=self.offsets.device)
            lengths = self.offsets[1:] - self.offsets[:-1]
            valid = slots < lengths[:, None]
            index = torch.where(valid, self.offsets[:-1, None] + slots, 0)
            self._padding = (index, valid.flatten().nonzero().flatten())
        return self._padding

    def key_mask(self, bias: bool, dtype: torch.dtype) -> Tensor | None:
        """Additive float mask ``[n, 1, 1, L]`` on the keys: ``log(weight)`` (``bias``) or 0, ``-inf`` on padding;
        ``None`` where it would add nothing (equal lengths, no bias)."""
        key = (bias, dtype)
        if key not in self._masks:
            count = len(self.lengths)
            if self.equal:
                mask = self.log_weights().reshape(count, 1, 1, self.longest) if bias else None
            else:
                index, slots = self.padding()
                keys = torch.full((count * self.longest,), float("-inf"), device=index.device)
                keys[slots] = self.log_weights() if bias else 0.0
                mask = keys.reshape(count, 1, 1, self.longest)
            self._masks[key] = None if mask is None else mask.to(dtype)
        return self._masks[key]

    def log_weights(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """``[P]`` per-key bias ``log(weight)`` in ``dtype`` (cached)."""
        if dtype not in self._log_weights:
            self._log_weights[dtype] = self.weights.log().to(dtype)
        return self._log_weights[dtype]

    def document_ids(self) -> Tensor:
        """int64 ``[P]``: the segment of every packed token."""
        counts = self.offsets[1:] - self.offsets[:-1]
        return torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts)

    def block_mask(self, device: torch.device) -> object:
        """FlexAttention block mask that keeps attention inside each segment (cached per device)."""
        key = str(device)
        if key not in self._block_masks:
            from torch.nn.attention.flex_attention import create_block_mask

            documents = self.document_ids().to(device)
            size = int(documents.numel())

            def same_segment(batch: Tensor, head: Tensor, query: Tensor, key_index: Tensor) -> Tensor:
                return documents[query] == documents[key_index]

            # compiled on CUDA: evaluated blockwise, never as a dense P x P mask
            compiled = torch.device(device).type == "cuda"
            self._block_masks[key] = create_block_mask(
                same_segment, None, None, size, size, device=key, _compile=compiled
            )
        return self._block_masks[key]


def resolve_backend(backend: str, device: torch.device) -> str:
    """The backend ``backend`` means on ``device``: ``auto`` is FlexAttention on CUDA (where Triton, which compiles
    it, is installed), SDPA elsewhere."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown attention backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if backend == "auto":
        if device.type != "cuda":
            return "sdpa"
        return "flex" if importlib.util.find_spec("triton") is not None else "padded"
    return backend


def _batched(q: Tensor, k: Tensor, v: Tensor, segments: Segments, bias: bool) -> Tensor:
    """Segments of one length: a plain batch for one SDPA call (the bias, if any, as its float mask)."""
    total, heads, dim = q.shape
    count, length = len(segments.lengths), segments.longest
    q, k, v = (t.reshape(count, length, heads, dim).transpose(1, 2) for t in (q, k, v))
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=segments.key_mask(bias, q.dtype))
    return out.transpose(1, 2).reshape(total, heads, dim)


def _padded(q: Tensor, k: Tensor, v: Tensor, segments: Segments, bias: bool) -> Tensor:
    """One SDPA call on the segments padded to the longest, ``-inf`` on padding keys."""
    _, heads, dim = q.shape
    index, slots = segments.padding()
    q, k, v = (t[index].transpose(1, 2) for t in (q, k, v))
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=segments.key_mask(bias, q.dtype)).transpose(1, 2)
    return out.reshape(-1, heads, dim).index_select(0, slots)


def _per_segment(q: Tensor, k: Tensor, v: Tensor, segments: Segments, bias: bool) -> Tensor:
    """One SDPA call per segment on views of the packed tensors: no padding, exactly the segments' FLOPs."""
    log_weights = segments.log_weights(q.dtype) if bias else None
    outputs = []
    for start, stop in zip(segments.bounds[:-1], segments.bounds[1:]):
        mask = None if log_weights is None else log_weights[start:stop][None]
        parts = (t[start:stop].transpose(0, 1)[None] for t in (q, k, v))
        outputs.append(F.scaled_dot_product_attention(*parts, attn_mask=mask)[0].transpose(0, 1))
    return torch.cat(outputs)


_COMPILED_FLEX: Callable[..., Tensor] | None = None


def _flex_function(device: torch.device) -> Callable[..., Tensor]:
    """``flex_attention``: compiled (once, dynamic shapes) on CUDA; eager elsewhere (slow, for checking)."""
    global _COMPILED_FLEX
    from torch.nn.attention.flex_attention import flex_attention

    if device.type != "cuda":
        return flex_attention
    if _COMPILED_FLEX is None:
        _COMPILED_FLEX = torch.compile(flex_attention, dynamic=True)
    return _COMPILED_FLEX


def _flex(q: Tensor, k: Tensor, v: Tensor, segments: Segments, bias: bool) -> Tensor:
    """FlexAttention over the whole packed sequence with a document mask and the bias as a score modifier."""
    q, k, v = (t.transpose(0, 1)[None] for t in (q, k, v))
    score_mod = None
    if bias:
        log_weights = segments.log_weights()

        def score_mod(score: Tensor, batch: Tensor, head: Tensor, query: Tensor, key: Tensor) -> Tensor:
            return score + log_weights[key]

    out = _flex_function(q.device)(q, k, v, score_mod=score_mod, block_mask=segments.block_mask(q.device))
    return out[0].transpose(0, 1)


def merged_attention(
    q: Tensor, k: Tensor, v: Tensor, merged: MergedTokens, bias: bool = True, backend: str = "auto"
) -> Tensor:
    """Softmax attention of packed ``q, k, v`` ``[P, heads, D]`` within each segment of ``merged`` (per frame,
    or per sequence for its :meth:`~MergedTokens.sequences` view) -> ``[P, heads, D]``.

    ``bias`` adds ``log(weight_j)`` to every logit of key j. ``backend``: one of :data:`BACKENDS`.
    """
    size = merged.layout.size
    if q.ndim != 3 or q.shape[0] != size or k.shape != q.shape or v.shape[:2] != q.shape[:2]:
        raise ValueError(
            f"q, k, v must be packed [P, heads, D] with P = {size} (the merged tokens'), got "
            f"{list(q.shape)}, {list(k.shape)}, {list(v.shape)}"
        )
    segments = merged.segments
    bias = bias and not segments.unit_weights
    resolved = resolve_backend(backend, q.device)
    if resolved == "flex" and (backend == "flex" or not (segments.equal and not bias)):
        return _flex(q, k, v, segments, bias)
    if merged.layout.is_permutation:
        return _in_original_order(q, k, v, merged)
    if segments.equal:
        return _batched(q, k, v, segments, bias)
    return (_padded if resolved == "padded" else _per_segment)(q, k, v, segments, bias)


def _in_original_order(q: Tensor, k: Tensor, v: Tensor, merged: MergedTokens) -> Tensor:
    """Nothing merged or dropped: dense SDPA with the tokens in their original order (the packed order puts
    patches in block order, and another key order sums the softmax differently), so the result is the dense
    model's bit for bit; the output goes back to the packed order."""
    order = merged.flat_index
    total, heads, dim = q.shape
    count = merged.layout.batch // merged.frames
    q, k, v = (t.index_select(0, order).reshape(count, -1, heads, dim).transpose(1, 2) for t in (q, k, v))
    out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(total, heads, dim)
    return out.new_empty(out.shape).index_copy_(0, order, out)
