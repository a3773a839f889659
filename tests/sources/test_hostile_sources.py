"""Hostile inputs to the image sources and the decoder: symbolic link loops, high bit-depth and odd image modes."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from come_distill.sources.datasets import find_trajectories, make_segments, split_trajectories
from come_distill.sources.images import ImageError, load_rgb


def frames(folder: Path, n: int = 4, size: tuple[int, int] = (16, 16)) -> Path:
    """`n` small distinct RGB PNG frames in `folder`."""
    folder.mkdir(parents=True)
    for i in range(n):
        Image.fromarray(np.full((*size, 3), 40 * i, np.uint8)).save(folder / f"{i:06d}.png")
    return folder


def test_a_symlink_loop_reads_each_trajectory_once_and_says_what_it_skipped(tmp_path):
    root = tmp_path / "loop"
    frames(root / "seq")
    (root / "self").symlink_to("../loop")  # the repro: loop/self -> loop
    skipped: list[str] = []
    found = find_trajectories(root, skipped=skipped)
    assert [t.key for t in found] == ["folders/-/seq"]
    assert len(skipped) == 1 and "self" in skipped[0] and "symbolic link" in skipped[0]
    # with one trajectory there is nothing to leak: no split holds a copy of another's frames
    splits = split_trajectories(found, (0.5, 0.25, 0.25))
    real = {s: {f.resolve() for t in ts for f in t.frames} for s, ts in splits.items()}
    assert not (real["train"] & real["val"]) and not (real["train"] & real["test"])


def test_two_links_to_one_sequence_and_a_linked_tartanair_trajectory_are_read_once(tmp_path):
    root = tmp_path / "data"
    frames(root / "a" / "seq")
    (root / "b").symlink_to(root / "a")  # the same folder under a second name
    skipped: list[str] = []
    assert [t.key for t in find_trajectories(root, skipped=skipped)] == ["a/-/seq"]
    assert skipped and "b" in skipped[0]

    ta = tmp_path / "ta" / "office" / "Easy"
    frames(ta / "P000" / "image_left")
    (ta / "P001").symlink_to(ta / "P000")  # a trajectory folder linked under another name
    skipped = []
    found = find_trajectories(tmp_path / "ta", skipped=skipped)
    assert [t.key for t in found] == ["office/Easy/P000"]
    assert "office/Easy/P001" in skipped[0] and "office/Easy/P000" in skipped[0]
    assert len(make_segments(found, 4)) == 1


def png16(path: Path, values: np.ndarray, color_type: int) -> Path:
    """A 16-bit PNG written by hand (grey 0, RGB 2, grey+alpha 4, RGBA 6), for Pillow's own decoder to read."""
    height, width = values.shape[:2]
    raw = b"".join(b"\x00" + values[i].astype(">u2").tobytes() for i in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 16, color_type, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
                     + chunk(b"IEND", b""))
    return path


RNG = np.random.default_rng(0)
GREY16 = RNG.integers(0, 65536, (6, 5)).astype(np.uint16)
RGB16 = RNG.integers(0, 65536, (6, 5, 3)).astype(np.uint16)


def test_16_bit_grey_is_scaled_not_saturated(tmp_path):
    Image.fromarray(GREY16).save(tmp_path / "grey.png")
    assert Image.open(tmp_path / "grey.png").mode == "I;16"
    expected = np.rint(GREY16 / 65535 * 255).astype(np.uint8)
    for path in (tmp_path / "grey.png", png16(tmp_path / "grey_by_hand.png", GREY16, 0)):
        rgb = load_rgb(path)
        assert rgb.dtype == np.uint8 and rgb.shape == (6, 5, 3)
        np.testing.assert_array_equal(rgb, np.repeat(expected[..., None], 3, axis=2))
    dark = np.full((4, 4), 1000, np.uint16)  # 1.5% grey: 255 before the fix
    Image.fromarray(dark).save(tmp_path / "dark.png")
    assert load_rgb(tmp_path / "dark.png").max() == 4


def test_16_bit_rgb_and_rgba_pngs_keep_their_colours(tmp_path):
    expected = RGB16 / 65535 * 255  # within one step of 8 bits (Pillow keeps the high byte)
    rgb = load_rgb(png16(tmp_path / "rgb.png", RGB16, 2))
    assert np.abs(rgb.astype(float) - expected).max() <= 1
    rgba = np.concatenate([RGB16, np.full((6, 5, 1), 30000, np.uint16)], axis=2)
    assert np.abs(load_rgb(png16(tmp_path / "rgba.png", rgba, 6)).astype(float) - expected).max() <= 1
    grey_alpha = np.stack([GREY16, np.full_like(GREY16, 500)], axis=2)
    got = load_rgb(png16(tmp_path / "la.png", grey_alpha, 4))
    assert np.abs(got.astype(float) - (GREY16 / 65535 * 255)[..., None]).max() <= 1


def test_palette_cmyk_la_rgba_bilevel_and_32_bit_modes(tmp_path):
    colours = RNG.integers(0, 256, (6, 5, 3)).astype(np.uint8)
    Image.fromarray(colours).convert("P", palette=Image.Palette.ADAPTIVE, colors=256).save(tmp_path / "p.png")
    palette = Image.open(tmp_path / "p.png")
    assert palette.mode == "P"
    np.testing.assert_array_equal(load_rgb(tmp_path / "p.png"), np.asarray(palette.convert("RGB")))

    cmyk = np.zeros((4, 4, 4), np.uint8)
    cmyk[..., 0] = 255  # full cyan: R 0, G and B 255
    Image.fromarray(cmyk, "CMYK").save(tmp_path / "c.jpg", quality=100)
    got = load_rgb(tmp_path / "c.jpg")
    assert got[..., 0].max() < 20 and got[..., 1:].min() > 235

    rgba = np.concatenate([colours, np.full((6, 5, 1), 10, np.uint8)], axis=2)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    np.testing.assert_array_equal(load_rgb(tmp_path / "rgba.png"), colours)  # alpha dropped, colours kept
    Image.fromarray(colours[..., 0]).convert("LA").save(tmp_path / "la.png")
    np.testing.assert_array_equal(load_rgb(tmp_path / "la.png"), np.repeat(colours[..., :1], 3, axis=2))
    Image.fromarray(colours[..., 0] > 127).save(tmp_path / "bw.png")
    assert set(np.unique(load_rgb(tmp_path / "bw.png"))) <= {0, 255}

    Image.fromarray(GREY16.astype(np.int32), "I").save(tmp_path / "i32.tif")
    np.testing.assert_array_equal(load_rgb(tmp_path / "i32.tif")[..., 0], np.rint(GREY16 / 65535 * 255))
    Image.fromarray(np.full((3, 3), 1 << 20, np.int32), "I").save(tmp_path / "big.tif")
    with pytest.raises(ImageError, match="big.tif.*outside 0..65535"):
        load_rgb(tmp_path / "big.tif")
    Image.fromarray(np.full((3, 3), 0.5, np.float32), "F").save(tmp_path / "f.tif")
    assert load_rgb(tmp_path / "f.tif").max() == 128


def test_16_bit_frames_reach_the_teacher_as_unit_floats_not_white(tmp_path):
    from come_distill.sources.datasets import Segment
    from come_distill.sources.images import SegmentFrames, to_unit_float

    ramp = np.tile(np.linspace(0, 65535, 28).astype(np.uint16), (28, 1))
    paths = []
    for i in range(2):
        Image.fromarray(ramp).save(tmp_path / f"{i}.png")
        paths.append(tmp_path / f"{i}.png")
    segment = Segment("e", "-", "t", 0, (0, 1), tuple(paths))
    images = to_unit_float(SegmentFrames([segment], (28, 28), 14)[0]["images"])
    assert images.min() == 0 and images.max() == 1  # the full range, as the 16-bit ramp spans it
    np.testing.assert_allclose(images[0, 0, 0].numpy(), np.linspace(0, 1, 28), atol=1 / 255)
