"""come-masks in the common dialect: several --ratios (a predictor and a teacher panel and two IoU columns each),
the size it used said in words, the old --p and --image-size H W with their warning, --debug."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from PIL import Image

from come_distill.evaluation.masks_cli import main
from come_distill.evaluation.pictures import LABEL_HEIGHT
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import save_safetensors

H, W = 56, 84


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("masks")
    folder = root / "frames"
    folder.mkdir()
    rng = np.random.default_rng(5)
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (250, 333, 3), dtype=np.uint8)).save(folder / f"f{i}.png")
    torch.manual_seed(1)
    info = {"layer": 4, "target": "depth", "image_size": [H, W], "segment_length": 3, "backbone": "vggt-tiny"}
    path = save_safetensors(ConfidencePredictor(96, 16).eval(), root / "p.safetensors", info)
    return root, ["--model", "vggt-tiny", "--predictor", str(path), "--images", str(folder), "--device", "cpu"]


def rows(out):
    return list(csv.DictReader((out / "masks.csv").open()))


def test_several_ratios_a_panel_pair_and_two_columns_each_and_the_size_in_words(inputs, capsys):
    root, args = inputs
    out = root / "two"
    assert main([*args, "--out", str(out), "--ratios", "0.6", "0.3"]) == 0
    said = capsys.readouterr().out
    assert ("frames (3 of 250x333, HxW) scaled to cover 56x84 (the predictor's training size) keeping their aspect "
            "ratio and centre-cropped, as come-cache does") in said
    table = rows(out)
    assert list(table[0]) == ["frame", "picture", "segment", "iou_p30", "iou_p60", "segment_iou_p30",
                              "segment_iou_p60"]
    assert len({r["segment_iou_p30"] for r in table}) == 1  # one segment, one value; the frames' are their own
    picture = np.asarray(Image.open(out / "f0.png").convert("RGB"))
    assert picture.shape == (H + LABEL_HEIGHT, 6 * W + 5 * 4, 3)  # frame, (predictor, teacher) x 2, confidence
    one = root / "one"
    assert main([*args, "--out", str(one), "--ratios", "0.3"]) == 0
    assert [{k: r[k] for k in ("frame", "iou_p30", "segment_iou_p30")} for r in table] == [
        {k: r[k] for k in ("frame", "iou_p30", "segment_iou_p30")} for r in rows(one)]


def test_the_old_spellings_give_what_the_new_ones_give(inputs, capsys):
    root, args = inputs
    new, old = root / "new", root / "old"
    assert main([*args, "--out", str(new), "--ratios", "0.4", "--image-size", "42x56"]) == 0
    with pytest.warns(FutureWarning) as caught:
        assert main([*args, "--out", str(old), "--p", "0.4", "--image-size", "42", "56"]) == 0
    assert {str(w.message) for w in caught if w.category is FutureWarning} == {
        "--p 0.4 is deprecated and goes in 0.3.0: write --ratios 0.4",
        "--image-size 42 56 is deprecated and goes in 0.3.0: write --image-size 42x56"}
    assert rows(old) == rows(new)
    assert (old / "f1.png").read_bytes() == (new / "f1.png").read_bytes()
    assert "scaled to cover 42x56 (--image-size)" in capsys.readouterr().out


def test_debug_is_a_flag_and_shows_the_traceback(inputs, capsys):
    root, args = inputs
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "--debug" in capsys.readouterr().out
    bad = [*args[:2], "--predictor", str(root / "none.safetensors"), *args[4:], "--out", str(root / "x")]
    assert main(bad) == 2
    assert "run with --debug" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError):
        main([*bad, "--debug"])
