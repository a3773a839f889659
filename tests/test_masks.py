"""Merge masks: grouping, exact k, tie-breaking, invariance, IoU."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from come_distill.masks import MERGE_RATIOS, expand_mask_to_patches, group_scores, iou, merge_count, merge_mask

groups = st.tuples(st.integers(1, 3), st.integers(1, 3))


@st.composite
def segments(draw):
    """Random [B, S, h, w] scores with few distinct values (so ties happen) and a group size."""
    group = draw(groups)
    b, s = draw(st.integers(1, 2)), draw(st.integers(1, 3))
    h, w = draw(st.integers(group[0], 8)), draw(st.integers(group[1], 8))
    values = draw(st.lists(st.integers(-3, 3), min_size=b * s * h * w, max_size=b * s * h * w))
    return torch.tensor(values, dtype=torch.float32).reshape(b, s, h, w), group


def test_group_scores_mean_and_remainder():
    scores = torch.arange(5 * 7, dtype=torch.float32).reshape(1, 1, 5, 7)
    grouped = group_scores(scores, (2, 3))
    assert grouped.shape == (1, 1, 2, 2)
    assert grouped[0, 0, 0, 0] == scores[0, 0, :2, :3].mean()
    assert grouped[0, 0, 1, 1] == scores[0, 0, 2:4, 3:6].mean()


def test_merge_count_rounds_half_up_exactly():
    assert merge_count(0.5, 5) == 3  # Python's round(2.5) would give 2
    assert merge_count(0.7, 5) == 4  # 0.7 * 5 is 3.4999999999999996 in binary floating point
    assert merge_count(0.3, 5) == 2  # 1.5 -> 2
    assert merge_count(0.2, 7) == 1  # 1.4 -> 1
    assert merge_count(0.9, 0) == 0
    assert [merge_count(p, 10) for p in MERGE_RATIOS] == [2, 3, 4, 5, 6, 7, 8, 9]
    with pytest.raises(ValueError):
        merge_count(1.5, 4)


@settings(max_examples=100, deadline=None)
@given(segments(), st.sampled_from(MERGE_RATIOS + (0.0, 1.0)))
def test_exact_k_per_segment(segment, p):
    scores, group = segment
    mask = merge_mask(scores, p, group)
    b, s, h, w = scores.shape
    assert mask.shape == (b, s, h // group[0], w // group[1]) and mask.dtype == torch.bool
    assert mask.flatten(1).sum(1).tolist() == [merge_count(p, mask[0].numel())] * b


@settings(max_examples=100, deadline=None)
@given(segments(), st.sampled_from(MERGE_RATIOS))
def test_merged_groups_score_no_higher_than_kept_and_ties_go_by_index(segment, p):
    scores, group = segment
    flat_mask = merge_mask(scores, p, group).flatten(1)
    flat = group_scores(scores, group).flatten(1)
    for row, mask in zip(flat, flat_mask, strict=True):
        if mask.any() and (~mask).any():
            assert row[mask].max() <= row[~mask].min()
            # among groups tied at the boundary value, the merged ones have the lower indices
            tied = (row == row[mask].max()).nonzero()[:, 0]
            merged = mask[tied]
            assert torch.equal(merged, merged.sort(descending=True).values)


def test_tie_breaking_by_flat_index():
    scores = torch.zeros(1, 2, 3, 3)
    mask = merge_mask(scores, 0.5, (1, 3))  # 6 tied groups, 3 merged: frame 0 rows 0..2
    assert mask[0, :, :, 0].tolist() == [[True, True, True], [False, False, False]]


@settings(max_examples=50, deadline=None)
@given(segments(), st.sampled_from(MERGE_RATIOS))
def test_invariant_to_strictly_increasing_transforms(segment, p):
    scores, group = segment
    group_means = group_scores(scores, group)
    transformed = torch.exp(group_means) * 3 + 1  # strictly increasing in the group score
    ones = (1, 1)
    assert torch.equal(merge_mask(group_means, p, ones), merge_mask(transformed, p, ones))
    assert torch.equal(merge_mask(scores, p, group), merge_mask(2 * scores - 5, p, group))


def test_edge_remainder_is_never_merged():
    scores = torch.zeros(1, 1, 7, 8)
    scores[..., 6, :] = -100.0  # the remainder row and column are the lowest
    scores[..., :, 6:] = -100.0
    patches = expand_mask_to_patches(merge_mask(scores, 0.9, (3, 3)), (7, 8), (3, 3))
    assert patches.shape == (1, 1, 7, 8)
    assert not patches[..., 6, :].any() and not patches[..., :, 6:].any()
    assert patches[..., :6, :6].sum() == 9 * merge_count(0.9, 4)


def test_expand_mask_to_patches():
    mask = torch.tensor([[[[True, False], [False, True]]]])
    patches = expand_mask_to_patches(mask, (5, 5), (2, 2))
    expected = torch.zeros(1, 1, 5, 5, dtype=torch.bool)
    expected[..., :2, :2] = expected[..., 2:4, 2:4] = True
    assert torch.equal(patches, expected)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 3), st.integers(1, 40), st.integers(0, 2**31))
def test_iou_self_complement_and_bounds(b, n, seed):
    gen = torch.Generator().manual_seed(seed)
    a = torch.rand(b, n, generator=gen) < 0.5
    other = torch.rand(b, n, generator=gen) < 0.5
    assert torch.equal(iou(a, a), torch.ones(b))
    both = a.any(1) & (~a).any(1)
    assert (iou(a, ~a)[both] == 0).all()
    value = iou(a, other)
    assert ((0 <= value) & (value <= 1)).all() and torch.equal(value, iou(other, a))


def test_iou_values():
    a = torch.tensor([[True, True, False, False], [False] * 4])
    b = torch.tensor([[True, False, True, False], [False] * 4])
    torch.testing.assert_close(iou(a, b), torch.tensor([1 / 3, 1.0]))
