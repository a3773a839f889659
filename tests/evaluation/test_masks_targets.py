"""come-masks with a predictor of a merge-cost target: the teacher's masks are those of the target it learned (the
roughness of the dense depth), not the teacher's confidence."""

from __future__ import annotations

import csv

import numpy as np
import torch
from PIL import Image

from come_distill.backbones import build
from come_distill.cache.targets import roughness
from come_distill.evaluation.masks_cli import main
from come_distill.merge.rule import activate
from come_distill.merging import run_dense
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import save_safetensors
from come_distill.sources.images import load_rgb, preprocess

from recomputed import iou_by_definition, reference_mask

H, W, P, GROUP = 56, 84, 0.5, (2, 3)


def test_a_roughness_predictor_is_compared_with_the_roughness_masks(tmp_path):
    rng = np.random.default_rng(5)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(folder / f"f{i}.png")
    torch.manual_seed(0)
    predictor = ConfidencePredictor(96, 16).eval()
    info = {"layer": 4, "target": "roughness", "image_size": [H, W], "segment_length": 2,
            "backbone": "vggt-tiny-synthetic"}
    path = save_safetensors(predictor, tmp_path / "p.safetensors", info)
    out = tmp_path / "out"
    assert main(["--model", "vggt-tiny-synthetic", "--predictor", str(path), "--images", str(folder), "--out",
                 str(out), "--ratios", str(P), "--group", "2x3"]) == 0
    teacher = build("vggt-tiny-synthetic")
    images = torch.stack([preprocess(load_rgb(f), (H, W), 14) for f in sorted(folder.glob("*.png"))])[None]
    dense = run_dense(teacher, images, 4)
    with torch.no_grad():
        scores = activate(predictor(dense.features))
    masks = reference_mask(scores, P, GROUP), reference_mask(roughness(dense.depth, 14), P, GROUP)
    confidence_mask = reference_mask(torch.nn.functional.avg_pool2d(dense.confidence, 14), P, GROUP)
    rows = list(csv.DictReader((out / "masks.csv").open()))
    assert float(rows[0]["segment_iou_p50"]) == round(iou_by_definition(*masks), 4)
    assert not torch.equal(masks[1], confidence_mask)  # the two targets merge other groups here
