"""come-masks' outputs read whole at a ratio and a non-square group of its own: masks.csv's rows and IoUs against
the merge rule written out (test_masks.reference_mask), and every panel of every picture: the frame, the
predictor's and the teacher's masks, and the teacher's confidence (viridis of its rank, bright = high)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from matplotlib import colormaps
from PIL import Image

from come_distill.backbones import build
from come_distill.backbones.teacher import pool_per_patch
from come_distill.evaluation.masks_cli import main
from come_distill.evaluation.pictures import LABEL_HEIGHT, overlay_mask
from come_distill.merge.rule import activate
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import save_safetensors
from come_distill.sources.images import load_rgb, preprocess

from recomputed import iou_by_definition, reference_mask

H, W, LENGTH, P, GROUP, GAP = 56, 84, 2, 0.3, (2, 3), 4  # 4 x 6 patches: 2 x 2 groups a frame


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Five frames of two sizes through come-masks in segments of 2 (the last one frame)."""
    root = tmp_path_factory.mktemp("masks")
    rng = np.random.default_rng(3)
    folder = root / "frames"
    folder.mkdir()
    for i in range(5):
        shape = (90, 120, 3) if i % 2 else (70, 140, 3)
        Image.fromarray(rng.integers(0, 255, shape, dtype=np.uint8)).save(folder / f"f{i:02d}.png")
    torch.manual_seed(0)
    predictor = ConfidencePredictor(96, 16).eval()
    info = {"layer": 4, "target": "depth", "image_size": [H, W], "segment_length": LENGTH, "backbone": "vggt-tiny"}
    path = save_safetensors(predictor, root / "p.safetensors", info)
    out = root / "out"
    args = ["--model", "vggt-tiny", "--predictor", str(path), "--images", str(folder), "--out", str(out),
            "--ratios", str(P), "--group", f"{GROUP[0]}x{GROUP[1]}"]
    assert main(args) == 0
    return folder, out, predictor


def expected_segments(folder, predictor):
    """Per segment: the frames as the teacher saw them (uint8), the teacher's pooled confidence, the predictor's
    activated scores, both masks by the rule written out, and their IoU."""
    teacher = build("vggt-tiny", targets=["depth"])
    frames = sorted(folder.glob("*.png"))
    for start in range(0, len(frames), LENGTH):
        chunk = frames[start : start + LENGTH]
        images = torch.stack([preprocess(load_rgb(f), (H, W), 14) for f in chunk])
        with torch.no_grad():
            run = teacher(images[None], layers=[4], targets=["depth"])
            scores = activate(predictor(run.features[4]))[0]
        conf = pool_per_patch(run.confidence["depth"], 14)[0]
        masks = reference_mask(scores[None], P, GROUP)[0], reference_mask(conf[None], P, GROUP)[0]
        value = iou_by_definition(*masks)
        frame_values = [iou_by_definition(a[None], b[None]) for a, b in zip(*masks)]
        shown = (images.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
        yield chunk, shown, conf, masks, value, frame_values


def patches(mask: torch.Tensor) -> torch.Tensor:
    """Group mask [S, 2, 2] -> patch mask [S, 4, 6], each group covering its 2 x 3 patches."""
    return mask.repeat_interleave(GROUP[0], 1).repeat_interleave(GROUP[1], 2)


def test_masks_csv_holds_each_frames_and_its_segments_iou_at_the_asked_ratio_and_group(run):
    folder, out, predictor = run
    rows = list(csv.DictReader((out / "masks.csv").open()))
    assert list(rows[0]) == ["frame", "picture", "segment", "iou_p30", "segment_iou_p30"]
    assert [(r["frame"], r["picture"], r["segment"]) for r in rows] == [
        (f"f{i:02d}.png", f"f{i:02d}.png", str(i // LENGTH)) for i in range(5)]
    segments = [(value, frames) for *_, value, frames in expected_segments(folder, predictor)]
    ious = [value for value, _ in segments]
    per_frame = [value for _, frames in segments for value in frames]
    assert len(set(ious)) > 1 and per_frame != [ious[i // LENGTH] for i in range(5)]  # a frame's own, not its segment's
    assert [float(r["segment_iou_p30"]) for r in rows] == [round(ious[i // LENGTH], 4) for i in range(5)]
    assert [float(r["iou_p30"]) for r in rows] == [round(value, 4) for value in per_frame]


def test_every_panel_of_every_picture_shows_what_it_names(run):
    folder, out, predictor = run
    differ = 0
    for chunk, shown, conf, (predicted, teacher), *_ in expected_segments(folder, predictor):
        differ += not torch.equal(predicted, teacher)
        ranks = conf.flatten().argsort().argsort().reshape(conf.shape).numpy() / (conf.numel() - 1)
        colours = (colormaps["viridis"](ranks)[..., :3] * 255).astype(np.uint8)
        for i, frame in enumerate(chunk):
            picture = np.asarray(Image.open(out / frame.name).convert("RGB"))
            assert picture.shape == (H + LABEL_HEIGHT, 4 * W + 3 * GAP, 3)
            body = picture[LABEL_HEIGHT:]
            cells = [body[:, k * (W + GAP) : k * (W + GAP) + W] for k in range(4)]
            assert np.array_equal(cells[0], shown[i])
            for cell, mask in zip(cells[1:3], (predicted, teacher)):
                assert np.array_equal(cell, overlay_mask(shown[i : i + 1], patches(mask)[i : i + 1])[0])
            big = colours[i].repeat(14, 0).repeat(14, 1)  # each patch its colour, nearest
            assert np.array_equal(cells[3], big)
    assert differ  # the two mask panels are told apart
