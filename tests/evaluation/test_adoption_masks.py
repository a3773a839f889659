"""come-masks over a folder of frames: one PNG per frame, the masks the metric's rule gives, the IoU per segment."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from PIL import Image

from come_distill.backbones import build
from come_distill.backbones.teacher import pool_per_patch
from come_distill.evaluation.masks_cli import main
from come_distill.evaluation.pictures import LABEL_HEIGHT, overlay_mask
from come_distill.merge.rule import activate, expand_mask_to_patches, iou, merge_mask
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import save_safetensors
from come_distill.sources.images import load_rgb, preprocess

SIZE = 112  # 8 x 8 patches of 14 px


@pytest.fixture
def setup(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(5):
        Image.fromarray(rng.integers(0, 255, (90, 120, 3), dtype=np.uint8)).save(folder / f"f{i:02d}.png")
    (folder / "notes.txt").write_text("not a frame")
    torch.manual_seed(0)
    predictor = ConfidencePredictor(96, 16).eval()
    info = {"layer": 4, "target": "depth", "image_size": [SIZE, SIZE], "segment_length": 3, "backbone": "vggt-tiny"}
    path = save_safetensors(predictor, tmp_path / "p.safetensors", info)
    return folder, path, predictor


def test_a_png_per_frame_with_the_masks_of_the_metric_rule(tmp_path, setup, capsys):
    folder, path, predictor = setup
    out = tmp_path / "out"
    assert main(["--model", "vggt-tiny", "--predictor", str(path), "--images", str(folder), "--out", str(out)]) == 0
    assert "5 frames in 2 segments" in capsys.readouterr().out
    rows = list(csv.DictReader((out / "masks.csv").open()))
    assert [r["frame"] for r in rows] == [f"f{i:02d}.png" for i in range(5)]
    assert [r["segment"] for r in rows] == ["0", "0", "0", "1", "1"]
    teacher = build("vggt-tiny", targets=["depth"])
    frames = sorted(folder.glob("*.png"))
    for segment, chunk in enumerate((frames[:3], frames[3:])):
        images = torch.stack([preprocess(load_rgb(f), (SIZE, SIZE), 14) for f in chunk])
        run = teacher(images[None], layers=[4], targets=["depth"])
        with torch.no_grad():
            scores = activate(predictor(run.features[4]))
        conf = pool_per_patch(run.confidence["depth"], 14)
        masks = merge_mask(scores, 0.5), merge_mask(conf, 0.5)
        expected = float(iou(*masks)[0])
        assert {float(r["segment_iou_p50"]) for r in rows if r["segment"] == str(segment)} == {round(expected, 4)}
        shown = (images.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
        drawn = expand_mask_to_patches(masks[0], (8, 8))[0]
        for i, frame in enumerate(chunk):
            picture = np.asarray(Image.open(out / f"{frame.stem}.png").convert("RGB"))
            assert picture.shape == (SIZE + LABEL_HEIGHT, 4 * SIZE + 3 * 4, 3)  # frame, predictor, teacher, conf
            body = picture[LABEL_HEIGHT:]
            assert np.array_equal(body[:, :SIZE], shown[i])
            assert np.array_equal(body[:, SIZE + 4 : 2 * SIZE + 4], overlay_mask(shown[i : i + 1], drawn[i : i + 1])[0])


def test_without_the_teacher_mask_and_bad_input(tmp_path, setup, capsys):
    folder, path, _ = setup
    out = tmp_path / "out"
    args = ["--model", "vggt-tiny", "--predictor", str(path), "--out", str(out)]
    assert main([*args, "--images", str(folder), "--no-teacher", "--segment-length", "5"]) == 0
    assert Image.open(out / "f00.png").size == (3 * SIZE + 2 * 4, SIZE + LABEL_HEIGHT)
    assert main([*args, "--images", str(tmp_path / "nowhere")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main([*args, "--images", str(folder), "--ratios", "1.5"]) == 2
    assert "argument --ratios: merge ratio '1.5' is not a number in [0, 1]" in capsys.readouterr().err
    wrong = save_safetensors(ConfidencePredictor(32, 8), tmp_path / "w.safetensors", {"layer": 4})
    assert main([*args[:2], "--predictor", str(wrong), "--out", str(out), "--images", str(folder)]) == 2
    assert "reads 32-dim features, vggt-tiny has 96" in capsys.readouterr().err
