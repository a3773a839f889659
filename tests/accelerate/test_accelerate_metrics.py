"""come-accelerate: depth metrics by hand, the depth crop against the image crop, aggregates, the FLOP model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from come_distill.accelerate.cost import count_flops
from come_distill.accelerate.data import cover_crop_depth, depth_file
from come_distill.accelerate.depth import depth_errors, pixel_mask
from come_distill.accelerate.report import aggregate, mean_ci
from come_distill.accelerate.theory import block_flops
from come_distill.common.layers import Block
from come_distill.demo.synthetic import SKY_DEPTH
from come_distill.evaluation.statistics import t_975
from come_distill.sources.images import preprocess


def test_depth_errors_by_hand() -> None:
    pred = torch.tensor([[[2.0, 6.0], [9.0, 8.0]]])
    ref = torch.tensor([[[1.0, 2.0], [3.0, SKY_DEPTH]]])  # sky: not valid
    merged = torch.tensor([[[False, False], [True, False]]])
    out = depth_errors(pred, ref, merged, max_depth=100.0)
    # scale over valid unmerged pixels: mean(1, 2) / mean(2, 6) = 0.375 -> aligned 0.75, 2.25, 3.375
    assert out["scale"] == pytest.approx(0.375)
    assert out["valid"] == pytest.approx(0.75)
    assert out["l1_unmerged"] == pytest.approx((0.25 + 0.25) / 2)
    assert out["delta_unmerged"] == pytest.approx(0.5)  # 1 / 0.75 = 1.33 fails, 2.25 / 2 = 1.125 passes
    assert out["l1_merged"] == pytest.approx(0.375)
    assert out["delta_merged"] == pytest.approx(1.0)  # 3.375 / 3 = 1.125
    assert out["l1_all"] == pytest.approx((0.25 + 0.25 + 0.375) / 3)
    assert out["delta_all"] == pytest.approx(2 / 3)


def test_depth_errors_valid_narrows_and_empty_sets() -> None:
    pred = torch.tensor([[[2.0, 4.0], [6.0, 8.0]]])
    ref = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    out = depth_errors(pred, ref)  # nothing merged: scale 0.5, perfect after it
    assert out["l1_all"] == pytest.approx(0.0) and out["delta_all"] == 1.0
    assert math.isnan(out["l1_merged"]) and math.isnan(out["delta_merged"])
    narrowed = depth_errors(pred, ref * torch.tensor([[[1.0, 1.0], [1.0, 2.0]]]),
                            valid=torch.tensor([[[True, True], [True, False]]]))
    assert narrowed["valid"] == pytest.approx(0.75) and narrowed["l1_all"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="no valid unmerged pixels"):
        depth_errors(pred, ref, torch.ones_like(pred, dtype=torch.bool))
    with pytest.raises(ValueError, match="shapes differ"):
        depth_errors(pred, ref[..., :1])


def test_pixel_mask() -> None:
    mask = torch.tensor([[True, False], [False, True]])
    pixels = pixel_mask(mask, 3)
    assert pixels.shape == (6, 6) and pixels[:3, :3].all() and not pixels[:3, 3:].any() and pixels[3:, 3:].all()


@pytest.mark.parametrize("source", [(192, 256), (256, 192), (224, 299)])
def test_depth_crop_lies_where_the_image_crop_lies(source: tuple[int, int]) -> None:
    """A coordinate ramp through both crops: the nearest-sampled depth sits on the bicubic image's pixels."""
    h, w = source
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    scale = 255 / max(h - 1, w - 1)
    rgb = np.stack([cols * scale, rows * scale, np.zeros_like(rows)], -1).round().astype(np.uint8)
    image = preprocess(rgb, (224, 224)).numpy() * 255
    for channel, ramp in ((0, cols), (1, rows)):
        depth = cover_crop_depth(ramp, (224, 224)) * scale
        diff = image[channel] - depth
        inner = diff[2:-2, 2:-2]  # bicubic clamps at the border
        assert np.abs(inner).max() <= 1.0  # uint8 rounding and sub-pixel sampling
        assert abs(inner.mean()) < 0.25 * scale


def test_depth_file_of_a_tartanair_frame(tmp_path) -> None:
    frame = tmp_path / "env" / "Easy" / "P000" / "image_left" / "000003_left.png"
    assert depth_file(frame) == tmp_path / "env" / "Easy" / "P000" / "depth_left" / "000003_left_depth.npy"


def test_mean_ci_and_aggregate() -> None:
    assert mean_ci([1.0, 3.0]) == pytest.approx((2.0, 12.706205 * math.sqrt(2) / math.sqrt(2)))  # t(0.975, 1)
    mean, half = mean_ci([5.0, float("nan")])
    assert mean == 5.0 and math.isnan(half)
    base = {"scorer": "random", "p": 0.5, "group": "3x3"}
    measurements = [
        {**base, "segment": "a", "merged_share": 0.4, "token_ratio": 0.6, "vs_dense_l1_all": 0.1},
        {**base, "segment": "b", "merged_share": 0.5, "token_ratio": 0.5, "vs_dense_l1_all": 0.3},
    ]
    costs = {("random", 0.5, "3x3"): {"speedup": 1.5, "dense_ms": 3.0, "merged_ms": 2.0, "flop_ratio": 0.6,
                                      "flop_ratio_theory": 0.59}}
    (row,) = aggregate(measurements, costs)
    assert row["segments"] == 2 and row["merged_share"] == pytest.approx(0.45) and row["speedup"] == 1.5
    assert row["vs_dense_l1_all"] == pytest.approx(0.2)
    assert row["vs_dense_l1_all_ci"] == pytest.approx(t_975(1) * np.std([0.1, 0.3], ddof=1) / math.sqrt(2))
    assert math.isnan(row["vs_gt_l1_all"])  # no ground truth measured


def test_block_flops_by_hand_and_by_the_counter() -> None:
    block = Block(8, 2, mlp_ratio=4.0)  # qkv 8x24, proj 8x8, fc1 8x32, fc2 32x8: 768 multiply-adds a token
    lengths = torch.tensor([[3, 5]])
    assert block_flops(block, lengths, "frame") == 2 * 768 * 8 + 4 * 8 * (3**2 + 5**2)
    assert block_flops(block, lengths, "global") == 2 * 768 * 8 + 4 * 8 * 8**2
    with torch.no_grad():
        counted = count_flops(lambda: block(torch.rand(2, 5, 8)))  # two frames of 5 tokens, dense attention
    assert counted == block_flops(block, torch.tensor([[5, 5]]), "frame")
