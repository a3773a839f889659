"""The merging runtime on a GPU: bf16 autocast, ratio 0 exact, compiled FlexAttention against SDPA.

Skipped without CUDA; a few seconds on a GPU machine (the first FlexAttention call compiles).
"""

from __future__ import annotations

import pytest
import torch

from come_distill.backbones import build
from come_distill.merging import MergeSettings, merge_tokens, merged_attention, run_dense, run_merged

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")


def _cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double().flatten().cpu(), b.double().flatten().cpu()
    return float(a @ b / (a.norm() * b.norm()))


def _norm(features: torch.Tensor) -> torch.Tensor:
    return features.norm(dim=-1)


def test_ratio_zero_on_the_gpu_is_the_dense_bf16_model_exactly() -> None:
    teacher = build("vggt-tiny", targets=["depth"]).cuda()
    images = torch.rand(1, 4, 3, 126, 126, generator=torch.Generator().manual_seed(0)).cuda()
    dense = run_dense(teacher, images, layer=3)
    merged = run_merged(teacher, images, _norm, MergeSettings(ratio=0.0), layer=3)
    assert torch.equal(merged.depth, dense.depth) and torch.equal(merged.confidence, dense.confidence)


def test_flex_and_sdpa_agree_on_the_gpu_and_match_the_cpu() -> None:
    teacher = build("vggt-tiny", targets=["depth"])
    images = torch.rand(1, 4, 3, 126, 126, generator=torch.Generator().manual_seed(1))
    cpu = run_merged(teacher, images, _norm, MergeSettings(ratio=0.5, attention="sdpa"), layer=3)
    teacher.cuda()
    runs = {
        backend: run_merged(teacher, images.cuda(), _norm, MergeSettings(ratio=0.5, attention=backend), layer=3)
        for backend in ("sdpa", "flex")
    }
    assert _cosine(runs["sdpa"].depth, runs["flex"].depth) > 0.999
    assert _cosine(runs["sdpa"].depth, cpu.depth) > 0.99

    tokens = torch.randn(4, 5 + 81, 64, device="cuda")
    merged = merge_tokens(tokens, torch.rand(4, 9, device="cuda") < 0.5, 5, (9, 9), (3, 3))
    q, k, v = torch.randn(3, merged.layout.size, 4, 32, device="cuda").unbind(0)
    for view in (merged, merged.sequences(2)):
        sdpa = merged_attention(q, k, v, view, backend="sdpa")
        torch.testing.assert_close(merged_attention(q, k, v, view, backend="flex"), sdpa, rtol=1e-3, atol=1e-3)
