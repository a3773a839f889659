"""Metrics and training-free baselines."""

import math

import pytest
import torch
from scipy.stats import spearmanr

from come_distill.baselines import feature_norm_scores, random_scores, similarity_scores
from come_distill.masks import MERGE_RATIOS
from come_distill.metrics import MergeMaskIoU, SegmentSpearman


def test_teacher_as_predictor_gives_iou_one():
    metric = MergeMaskIoU()
    target = torch.rand(3, 2, 9, 12)
    metric.update(target, target)
    metric.update(2 * target + 1, target)
    out = metric.compute()
    assert set(out) == {f"iou@{p:g}{s}" for p in MERGE_RATIOS for s in ("", "_ci_low", "_ci_high")} | {"iou_mean"}
    assert "iou@0.5" in out
    assert all(v.item() == pytest.approx(1.0) for v in out.values())


def test_mean_and_ci_on_a_hand_example():
    # One frame of 1 x 4 groups (group (1, 1)); at p = 0.5 two groups merge.
    target = torch.tensor([0.0, 1.0, 2.0, 3.0]).reshape(1, 1, 1, 4)  # merges groups {0, 1}
    preds = torch.stack(
        [
            torch.tensor([0.0, 1.0, 2.0, 3.0]),  # {0, 1}: IoU 1
            torch.tensor([0.0, 2.0, 1.0, 3.0]),  # {0, 2}: IoU 1/3
            torch.tensor([3.0, 2.0, 1.0, 0.0]),  # {2, 3}: IoU 0
        ]
    ).reshape(3, 1, 1, 4)
    metric = MergeMaskIoU(ratios=(0.5,), group=(1, 1))
    metric.update(preds, target.expand(3, -1, -1, -1))
    out = metric.compute()
    values = torch.tensor([1.0, 1 / 3, 0.0])
    half = 1.959963984540054 * values.std() / math.sqrt(3)
    torch.testing.assert_close(out["iou@0.5"], values.mean())
    torch.testing.assert_close(out["iou@0.5_ci_low"], values.mean() - half)
    torch.testing.assert_close(out["iou@0.5_ci_high"], values.mean() + half)
    torch.testing.assert_close(out["iou_mean"], values.mean())


def test_single_segment_has_zero_width_interval():
    metric = MergeMaskIoU(ratios=(0.5,), group=(1, 1))
    metric.update(torch.rand(1, 1, 2, 2), torch.rand(1, 1, 2, 2))
    out = metric.compute()
    assert out["iou@0.5_ci_low"] == out["iou@0.5"] == out["iou@0.5_ci_high"]


def test_states_sync_by_concatenation():
    for metric in (MergeMaskIoU(), SegmentSpearman()):
        assert set(metric._reductions) and all(
            metric._reductions[name].__name__ == "dim_zero_cat" for name in metric._defaults
        )
        assert all(default == [] for default in metric._defaults.values())


def test_reset_clears_segments():
    metric = MergeMaskIoU(ratios=(0.5,))
    metric.update(torch.rand(2, 1, 6, 6), torch.rand(2, 1, 6, 6))
    metric.reset()
    target = torch.rand(1, 1, 6, 6)
    metric.update(target, target)
    assert metric.compute()["iou@0.5"] == 1.0


def test_segment_spearman_averages_per_segment():
    gen = torch.Generator().manual_seed(0)
    preds, target = torch.rand(4, 2, 5, 5, generator=gen), torch.rand(4, 2, 5, 5, generator=gen)
    metric = SegmentSpearman()
    metric.update(preds[:3], target[:3])
    metric.update(preds[3:], target[3:])
    expected = sum(spearmanr(p.flatten(), t.flatten()).statistic for p, t in zip(preds, target, strict=True)) / 4
    assert metric.compute().item() == pytest.approx(expected, abs=1e-5)
    perfect = SegmentSpearman()
    perfect.update(target.exp(), target)
    assert perfect.compute().item() == pytest.approx(1.0, abs=1e-6)


def test_baselines_shapes_and_meaning():
    features = torch.randn(2, 3, 4, 5, 16, dtype=torch.float16)
    generator = torch.Generator().manual_seed(0)
    for scores in (random_scores(features, generator), feature_norm_scores(features), similarity_scores(features)):
        assert scores.shape == (2, 3, 4, 5) and scores.dtype == torch.float32 and scores.isfinite().all()
    torch.testing.assert_close(feature_norm_scores(features), features.float().norm(dim=-1))
    one = random_scores(features, torch.Generator().manual_seed(1))
    assert torch.equal(one, random_scores(features, torch.Generator().manual_seed(1)))


def test_similarity_scores_mark_redundant_patches_low():
    common = torch.randn(8)
    features = common.repeat(1, 1, 3, 3, 1)  # every patch identical ...
    features[0, 0, 1, 1] = -common  # ... except one, the most distinctive
    scores = similarity_scores(features)
    assert scores[0, 0, 1, 1] == scores.max() and scores[0, 0, 0, 0] < scores[0, 0, 1, 1]
    unit = torch.nn.functional.normalize(torch.randn(1, 2, 2, 3, 8), dim=-1)
    flat = unit.reshape(2, 6, 8)
    cos = flat @ flat.transpose(1, 2)
    expected = -(cos.sum(-1) - 1) / 5
    torch.testing.assert_close(similarity_scores(unit), expected.reshape(1, 2, 2, 3))
