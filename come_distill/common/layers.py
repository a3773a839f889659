"""Transformer building blocks shared by the teacher backbones (DINOv2, VGGT, Pi3, ...) and the predictor.

Parameter names follow the DINOv2 / VGGT convention (``attn.qkv.weight``, ``ls1.gamma``,
``mlp.fc1.weight``, ...) so that released checkpoints load without renaming.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "Attention",
    "Block",
    "LayerScale",
    "Mlp",
    "PatchEmbed",
    "RotaryPositionEmbedding2D",
    "SwiGLU",
    "patch_positions",
]


class Mlp(nn.Module):
    """Two-layer feed-forward network ``fc2(act(fc1(x)))``."""

    def __init__(
        self,
        in_features: int,
        hidden_features: int | None = None,
        out_features: int | None = None,
        act_layer: Callable[[], nn.Module] = nn.GELU,
        bias: bool = True,
    ) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = act_layer()
        self.fc2 = nn.Linear(hidden_features, out_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class SwiGLU(nn.Module):
    """Gated feed-forward network ``w3(silu(a) * b)`` with ``a, b`` the halves of ``w12(x)`` (DINOv2 ViT-g).

    The hidden size is DINOv2's: two thirds of ``hidden_features``, rounded up to a multiple of 8.
    """

    def __init__(
        self, in_features: int, hidden_features: int | None = None, out_features: int | None = None, bias: bool = True
    ) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        hidden = (int(hidden_features * 2 / 3) + 7) // 8 * 8
        self.w12 = nn.Linear(in_features, 2 * hidden, bias=bias)
        self.w3 = nn.Linear(hidden, out_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        gate, value = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(gate) * value)


class LayerScale(nn.Module):
    """Per-channel learnable scale ``x * gamma`` (CaiT layer scale)."""

    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class PatchEmbed(nn.Module):
    """Non-overlapping patches to tokens: ``[N, C, H, W] -> [N, (H/p)*(W/p), D]``, row-major."""

    def __init__(self, patch_size: int, in_chans: int = 3, embed_dim: int = 768) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


def patch_positions(height: int, width: int, device: torch.device | None = None) -> Tensor:
    """Integer ``(y, x)`` coordinates of a ``height x width`` patch grid, row-major: ``[height*width, 2]``."""
    ys = torch.arange(height, device=device)
    xs = torch.arange(width, device=device)
    return torch.cartesian_prod(ys, xs)


class RotaryPositionEmbedding2D(nn.Module):
    """Axial 2D rotary position embedding (as in VGGT and CroCo).

    The head dimension is split in two halves: the first half is rotated by the token's
    y coordinate, the second by its x coordinate. Within each half, channel ``i`` and
    ``i + d/2`` form a rotation pair with angle ``pos / frequency ** (2j / d)``.

    Args:
        frequency: Base frequency of the rotation angles.
    """

    def __init__(self, frequency: float = 100.0) -> None:
        super().__init__()
        self.frequency = float(frequency)

    def _rotate(self, x: Tensor, positions: Tensor) -> Tensor:
        dim = x.shape[-1]
        exponents = torch.arange(0, dim, 2, device=x.device, dtype=torch.float32) / dim
        inv_freq = 1.0 / (self.frequency**exponents)
        angles = positions.to(torch.float32)[:, None, :, None] * inv_freq
        angles = torch.cat((angles, angles), dim=-1)
        x1, x2 = x.chunk(2, dim=-1)
        rotated = torch.cat((-x2, x1), dim=-1)
        return x * angles.cos().to(x.dtype) + rotated * angles.sin().to(x.dtype)

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        """Rotate ``x`` ``[B, heads, N, D]`` by ``positions`` ``[B or 1, N, 2]`` (integer y, x)."""
        if x.shape[-1] % 4:
            raise ValueError(f"2D RoPE needs a head dimension divisible by 4, got {x.shape[-1]}")
        y_half, x_half = x.chunk(2, dim=-1)
        return torch.cat((self._rotate(y_half, positions[..., 0]), self._rotate(x_half, positions[..., 1])), dim=-1)


class Attention(nn.Module):
    """Multi-head self-attention with optional q/k LayerNorm and 2D RoPE.

    Args:
        dim: Token dimension.
        num_heads: Number of heads (``dim`` must be divisible by it).
        qkv_bias: Bias of the fused ``qkv`` projection.
        proj_bias: Bias of the output projection.
        qk_norm: LayerNorm over the head dimension of queries and keys.
        rope: Rotary embedding applied to queries and keys (then ``pos`` is required).
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 8,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
        rope: RotaryPositionEmbedding2D | None = None,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.rope = rope

    def heads(self, x: Tensor, pos: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Queries, keys and values ``[B, heads, N, D]`` of ``x`` ``[B, N, C]``: projected, normed, rotated."""
        batch, tokens, _ = x.shape
        qkv = self.qkv(x).reshape(batch, tokens, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            if pos is None:
                raise ValueError("this attention layer uses RoPE and needs token positions (pos)")
            q, k = self.rope(q, pos), self.rope(k, pos)
        return q, k, v

    def output(self, x: Tensor) -> Tensor:
        """Attended values ``[B, heads, N, D]`` -> output tokens ``[B, N, C]`` (heads joined, projected)."""
        batch, _, tokens, _ = x.shape
        return self.proj(x.transpose(1, 2).reshape(batch, tokens, self.num_heads * self.head_dim))

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        return self.output(F.scaled_dot_product_attention(*self.heads(x, pos)))


class Block(nn.Module):
    """Pre-norm transformer block: ``x + ls1(attn(norm1(x)))`` then ``x + ls2(mlp(norm2(x)))``.

    Args:
        dim: Token dimension.
        num_heads: Attention heads.
        mlp_ratio: Hidden size of the MLP relative to ``dim``.
        qkv_bias, proj_bias, ffn_bias: Biases of the attention and MLP projections.
        init_values: Initial LayerScale value; ``None`` (or 0) means no layer scale.
        qk_norm: LayerNorm on queries and keys.
        norm_eps: Epsilon of ``norm1``/``norm2`` (DINOv2 uses 1e-6, VGGT's aggregator 1e-5).
        rope: Rotary embedding for the attention.
        swiglu: A :class:`SwiGLU` feed-forward network (``mlp.w12``, ``mlp.w3``) instead of :class:`Mlp`.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        init_values: float | None = None,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: RotaryPositionEmbedding2D | None = None,
        swiglu: bool = False,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        ffn = SwiGLU if swiglu else Mlp
        self.mlp = ffn(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        return x + self.ls2(self.mlp(self.norm2(x)))
