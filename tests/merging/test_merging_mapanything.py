"""The merged MapAnything: ratio 0 is the dense model exactly; ratio 0.5 is the dense model on group means."""

from __future__ import annotations

import pytest
import torch
from test_merging_teachers import _group_means

from come_distill.backbones import build
from come_distill.backbones.dinov2 import imagenet_normalize
from come_distill.merging import MergeSettings, merge_tokens, run_dense, run_merged
from come_distill.merging.mapanything import with_sequence_tokens

LAYER = 3
GRID = (6, 7)  # 2 x 2 groups of 3 x 3 and a remainder row and column


@pytest.fixture(scope="module")
def teacher():
    """Layer scale 1 (the released init is 1e-5) so that the info-sharing blocks weigh in the outputs."""
    return build("mapanything-tiny", init_values=1.0)


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return torch.rand(2, 3, 3, 14 * GRID[0], 14 * GRID[1], generator=torch.Generator().manual_seed(0))


def feature_norm(features: torch.Tensor) -> torch.Tensor:
    return features.norm(dim=-1)


@pytest.mark.parametrize(("mode", "bias"), [("merge", True), ("merge", False), ("pick", True), ("drop", True)])
def test_ratio_zero_is_the_dense_model_exactly(teacher, images, mode: str, bias: bool) -> None:
    dense = run_dense(teacher, images, layer=LAYER, scorer=feature_norm)
    merged = run_merged(teacher, images, feature_norm, MergeSettings(ratio=0.0, mode=mode, bias=bias), layer=LAYER)
    assert torch.equal(merged.depth, dense.depth) and torch.equal(merged.confidence, dense.confidence)
    assert torch.equal(merged.features, dense.features) and torch.equal(merged.scores, dense.scores)
    assert torch.equal(merged.packed_lengths, dense.packed_lengths)
    assert merged.packed_lengths.unique().tolist() == [1 + GRID[0] * GRID[1]]


def test_dense_outputs_are_the_teachers_own(teacher, images) -> None:
    dense = run_dense(teacher, images, layer=LAYER)
    own = teacher(images, layers=[LAYER], targets=["depth"])
    assert torch.equal(dense.confidence, own.confidence["depth"]) and torch.equal(dense.features, own.features[LAYER])


def test_merged_equals_the_dense_model_on_replicated_group_means(teacher, images) -> None:
    """A merged token with weight G attends and is attended as its G identical copies would: the dense model
    with every merged group replaced by its mean after layer L is the merged model, up to float rounding.
    Written with the dense model's own steps, as a check of the whole path (scale token included)."""
    model = teacher.model
    out = run_merged(teacher, images, feature_norm, MergeSettings(ratio=0.5), layer=LAYER)
    assert out.mask.any() and not out.mask.all()
    with torch.inference_mode():
        x = model.vit.prepare_tokens(imagenet_normalize(images).reshape(6, 3, *images.shape[-2:]))
        for block in model.vit.blocks[:LAYER]:
            x = block(x)
        x = _group_means(x, out.mask.reshape(6, -1), 1, GRID)
        for block in model.vit.blocks[LAYER:]:
            x = block(x)
        confidence, depth = model.decode(x, 3, images.shape[-2:])
    torch.testing.assert_close(out.confidence, confidence, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out.depth, depth, rtol=1e-4, atol=1e-5)
    unbiased = run_merged(teacher, images, feature_norm, MergeSettings(0.5, bias=False), layer=LAYER)
    assert (unbiased.depth - depth).abs().max() > 100 * (out.depth - depth).abs().max()


@pytest.mark.parametrize("mode", ["merge", "pick", "drop"])
def test_attention_backends_agree(teacher, images, mode: str) -> None:
    settings = {backend: MergeSettings(ratio=0.5, mode=mode, attention=backend) for backend in ("sdpa", "padded")}
    outs = {backend: run_merged(teacher, images, feature_norm, s, layer=LAYER) for backend, s in settings.items()}
    torch.testing.assert_close(outs["sdpa"].confidence, outs["padded"].confidence, rtol=1e-5, atol=1e-6)
    assert not torch.equal(outs["sdpa"].confidence, run_dense(teacher, images, layer=LAYER).confidence)


def test_sequence_layout_appends_the_extra_token_to_each_sequence() -> None:
    """Frames regrouped into sequences of 3, one extra token last in each: segments, weights and positions."""
    tokens = torch.randn(6, 1 + 42, 4)
    mask = torch.tensor([[True, False, False, True]] * 3 + [[False] * 4] * 3)
    merged = merge_tokens(tokens, mask, 1, GRID)
    sequences = with_sequence_tokens(merged, 3)
    lengths = torch.tensor(merged.lengths).reshape(2, 3).sum(1) + 1
    assert sequences.layout.lengths == tuple(lengths.tolist())
    extra = torch.randn(2, 4)
    joined = sequences.join(merged, extra)
    assert torch.equal(joined.tokens[torch.cumsum(lengths, 0) - 1], extra)
    assert torch.equal(joined.weights[sequences.frame_positions], merged.weights)
    back, parted = sequences.part(joined, merged)
    assert torch.equal(back.tokens, merged.tokens) and torch.equal(parted, extra)
    dense = torch.cat((tokens.reshape(2, -1, 4), extra[:, None]), dim=1)
    assert torch.equal(joined.layout.pack(dense), joined.tokens)
