"""Frame decoding, cover-resize + centre-crop geometry, thumbnails, and the SegmentFrames dataset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from come_distill.sources.datasets import Segment
from come_distill.sources.images import (
    ImageError,
    SegmentFrames,
    collate_segments,
    default_thumb_size,
    load_rgb,
    preprocess,
    thumbnail,
    to_unit_float,
)


def _png(path: Path, img: np.ndarray) -> Path:
    """Write ``img`` as a PNG and return its path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path)
    return path


def _noise(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A random uint8 RGB frame (compresses badly, so truncation hits pixel data)."""
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _segment(paths: list[Path]) -> Segment:
    """A segment over ``paths``."""
    return Segment("env", "Easy", "P000", 0, tuple(range(len(paths))), tuple(paths))


def test_load_rgb_modes(tmp_path):
    img = _noise(5, 7)
    assert np.array_equal(load_rgb(_png(tmp_path / "rgb.png", img)), img)
    gray = load_rgb(_png(tmp_path / "gray.png", img[..., 0]))
    assert gray.shape == (5, 7, 3) and gray.dtype == np.uint8 and np.array_equal(gray[..., 2], img[..., 0])
    rgba = np.concatenate([img, np.full((5, 7, 1), 9, np.uint8)], axis=-1)
    assert np.array_equal(load_rgb(_png(tmp_path / "rgba.png", rgba)), img)


def test_truncated_non_image_and_missing_raise_image_error(tmp_path):
    good = _png(tmp_path / "good.png", _noise(64, 64))
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    for path in (truncated, text, tmp_path / "missing.png"):
        with pytest.raises(ImageError, match=path.name) as info:
            load_rgb(path)
        assert isinstance(info.value, ValueError)


def test_cover_resize_and_centre_crop_geometry():
    h, w = 480, 640
    ramp_x = np.broadcast_to(np.linspace(0, 255, w, dtype=np.float32)[None, :, None], (h, w, 3))
    out = preprocess(np.ascontiguousarray(ramp_x.round().astype(np.uint8)), (518, 518), 14)
    assert out.shape == (3, 518, 518) and out.dtype == torch.float32 and out.is_contiguous()
    assert 0.0 <= out.min() and out.max() <= 1.0
    # height scales 480 -> 518 exactly; width 640 -> 691, of which columns 86..603 are kept
    scale = 691 / 640
    expected = (np.array([0, 258, 517]) + 86 + 0.5) / scale - 0.5
    got = out[0, 259, [0, 258, 517]].numpy() * 255 * (w - 1) / 255
    assert np.allclose(got, expected, atol=3)  # two uint8 roundings of a 640 px ramp: ~2.5 px
    row = out[0, 100].numpy()
    assert abs(row[0] + row[-1] - 1.0) < 0.01  # symmetric about the centre
    ramp_y = np.ascontiguousarray(np.transpose(ramp_x, (1, 0, 2)).round().astype(np.uint8))  # [640, 480]
    tall = preprocess(ramp_y, (518, 518), 14)  # portrait: crop top and bottom instead
    assert abs(tall[0, 0, 200] + tall[0, -1, 200] - 1.0) < 0.01 and tall[0, 0, 200] > 0.05


def test_centre_marker_stays_in_the_centre():
    img = np.zeros((480, 640, 3), np.uint8)
    img[230:250, 310:330] = (255, 0, 0)
    out = preprocess(img, (252, 252), 14)
    ys, xs = np.nonzero(out[0].numpy() > 0.5)
    assert abs(ys.mean() - 125.5) < 1 and abs(xs.mean() - 125.5) < 1


def test_same_size_is_untouched_and_shapes_follow_size():
    img = _noise(28, 42)
    assert torch.equal(preprocess(img, (28, 42), 14), torch.from_numpy(img).permute(2, 0, 1).float() / 255)
    assert preprocess(_noise(100, 50), (56, 112), 14).shape == (3, 56, 112)


@pytest.mark.parametrize("size", [(518, 500), (0, 14), (100, 140)])
def test_size_must_be_a_multiple_of_the_patch(size):
    with pytest.raises(ValueError, match="multiples of the patch size 14"):
        preprocess(_noise(48, 64), size, 14)
    with pytest.raises(ValueError, match="multiples"):
        SegmentFrames([], size, 14)


def test_preprocess_rejects_non_uint8_rgb():
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((10, 10), np.uint8))


def test_thumbnail():
    assert default_thumb_size((518, 518), 14) == (148, 148)
    assert default_thumb_size((280, 518), 14) == (80, 148)
    thumb = thumbnail(_noise(480, 640))
    assert thumb.shape == (148, 148, 3) and thumb.dtype == np.uint8
    assert thumbnail(_noise(480, 640), (20, 30)).shape == (20, 30, 3)


def test_segment_frames_item_with_mixed_sizes(tmp_path):
    paths = [_png(tmp_path / "a.png", _noise(48, 64)), _png(tmp_path / "b.png", _noise(30, 30, 1))]
    item = SegmentFrames([_segment(paths)], (28, 42), 14)[0]
    assert item["key"] == "env/Easy/P000/000000"
    assert item["images"].shape == (2, 3, 28, 42) and item["images"].dtype == torch.uint8  # converted on the device
    assert torch.equal(to_unit_float(item["images"][0]), preprocess(_noise(48, 64), (28, 42), 14))
    assert item["thumbs"].shape == (2, 8, 12, 3) and item["thumbs"].dtype == torch.uint8
    assert item["meta"] == {"frames": [str(p) for p in paths], "indices": [0, 1], "source_sizes": [[48, 64], [30, 30]]}


def test_segment_frames_error_item_and_collate(tmp_path):
    good = _png(tmp_path / "good.png", _noise(64, 64))
    bad = tmp_path / "bad.png"
    bad.write_bytes(good.read_bytes()[:100])
    data = SegmentFrames([_segment([good, good]), _segment([good, bad])], (28, 28), 14, thumb_size=(4, 4))
    failed = data[1]
    assert set(failed) == {"key", "error"} and "bad.png" in failed["error"]
    batch = next(iter(DataLoader(data, batch_size=2, collate_fn=collate_segments)))
    assert batch["keys"] == ["env/Easy/P000/000000"]
    assert batch["images"].shape == (1, 2, 3, 28, 28) and batch["thumbs"].shape == (1, 2, 4, 4, 3)
    assert len(batch["meta"]) == 1 and batch["errors"] == [failed]
    none = collate_segments([failed])
    assert none["images"] is None and none["thumbs"] is None and none["keys"] == [] and none["errors"] == [failed]
