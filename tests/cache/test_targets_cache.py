"""come-cache with merge-cost targets: their fields hold what the definitions give on the frames, the manifest records
how they were computed, the confidence fields keep their bytes, and ambiguous or changed settings are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from come_distill.backbones import build
from come_distill.cache.builder import BuildConfig, build_cache
from come_distill.cache.cli import main as come_cache
from come_distill.cache.formats import read_shard
from come_distill.cache.manifest import CacheSettingsError
from come_distill.cache.reader import Cache
from come_distill.cache.targets import merge_cost, roughness
from come_distill.common.errors import UsageError
from come_distill.merging import run_dense
from come_distill.sources.images import SegmentFrames, to_unit_float
from come_distill.sources.segments import plan_segments, sample_key

from synthetic_cache import small_tartanair

SIZE = (112, 140)  # 8 x 10 patches: 2 x 3 groups of 3x3, a remainder row pair and column
TARGETS = ("depth", "roughness", "merge_cost")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return small_tartanair(tmp_path_factory.mktemp("tartanair"), trajectories_per_env=1)


def config(dataset, out, **kw) -> BuildConfig:
    base = dict(data=dataset, out=out, model="vggt-tiny-synthetic", layers=(4,), targets=TARGETS, image_size=SIZE,
                segment_length=4, workers=0, device="cpu")
    return BuildConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def built(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("caches")
    build_cache(config(dataset, out / "costs"))
    build_cache(config(dataset, out / "confidence", targets=("depth",)))
    return out / "costs", out / "confidence"


def samples(root, fields) -> dict[str, dict]:
    cache = Cache(root)
    return {s["__key__"]: s for split in cache.splits for shard in cache.shards(split)
            for s in read_shard(shard.path, cache.format, fields)}


def test_the_manifest_records_the_targets_and_how_the_merge_costs_were_computed(built):
    costs, confidence = (json.loads((root / "manifest.json").read_text()) for root in built)
    assert costs["targets"] == list(TARGETS)
    params = costs["target_params"]
    assert set(params) == {"roughness", "merge_cost"}
    assert params["roughness"] == {"kind": "merge cost", "radius": 1, "measure": params["roughness"]["measure"]}
    assert {k: params["merge_cost"][k] for k in ("kind", "layer", "group", "pattern", "mode", "variant", "bias")} == {
        "kind": "merge cost", "layer": 4, "group": [3, 3], "pattern": "checkerboard", "mode": "merge",
        "variant": "fused", "bias": True}
    assert "target_params" not in confidence  # a confidence cache's header is what it was before


def frames_of(dataset, cfg: BuildConfig):
    """Each segment the build planned, decoded as come-cache decodes it: (cache key, images [1, S, 3, H, W])."""
    _, segments = plan_segments(cfg.segment_plan)
    frames = SegmentFrames([s for split in segments.values() for s in split], tuple(cfg.image_size), 14)
    for item in (frames[i] for i in range(len(frames))):
        yield sample_key(item["key"]), to_unit_float(item["images"][None])


def check_merge_costs(stored: dict[str, dict], dataset, cfg: BuildConfig) -> None:
    """The stored roughness and merge_cost of every segment are the definitions' on its frames."""
    teacher = build("vggt-tiny-synthetic")
    for key, images in frames_of(dataset, cfg):
        dense = run_dense(teacher, images, 4)
        got = stored[key]
        assert got["roughness"].dtype == got["merge_cost"].dtype == np.float32
        np.testing.assert_allclose(got["roughness"], roughness(dense.depth, 14)[0].numpy(), rtol=1e-5, atol=1e-6)
        expected = merge_cost(teacher, images, dense.depth, 4, tuple(cfg.merge_group))[0].numpy()
        np.testing.assert_allclose(got["merge_cost"], expected, rtol=1e-5, atol=1e-6)
        assert got["merge_cost"].max() > 0


def test_the_fields_hold_the_targets_of_the_same_frames_and_the_confidence_keeps_its_bytes(dataset, built):
    costs, confidence = built
    stored = samples(costs, ("l4", "depth_conf", "roughness", "merge_cost"))
    plain = samples(confidence, ("l4", "depth_conf"))
    assert stored.keys() == plain.keys() and len(stored) == 6
    for key, sample in stored.items():
        assert sample["depth_conf"].tobytes() == plain[key]["depth_conf"].tobytes()
        assert sample["l4"].tobytes() == plain[key]["l4"].tobytes()
        assert sample["merge_cost"].shape == sample["roughness"].shape == (4, 8, 10)
    check_merge_costs(stored, dataset, config(dataset, costs))


def test_a_merge_cost_over_several_layers_is_refused_before_anything_is_written(dataset, tmp_path):
    with pytest.raises(UsageError, match="merge_cost target merges after one layer"):
        build_cache(config(dataset, tmp_path / "c", layers=(2, 4)))
    assert not (tmp_path / "c").exists()


def test_resuming_with_another_merge_group_is_refused_naming_it(dataset, built):
    with pytest.raises(CacheSettingsError, match=r"target_params\.merge_cost\.group"):
        build_cache(config(dataset, built[0], merge_group=(2, 2)))


def test_the_command_line_takes_the_new_targets_and_their_group_and_refuses_an_unknown_one(dataset, tmp_path, capsys):
    assert come_cache(["--data", str(dataset), "--out", str(tmp_path / "c"), "--layer", "4", "--target",
                       "smoothness"]) == 2
    assert "'smoothness'" in capsys.readouterr().err
    assert come_cache(["--data", str(dataset), "--out", str(tmp_path / "c"), "--model", "vggt-tiny-synthetic",
                       "--layer", "4", "--target", "roughness", "merge_cost", "--merge-group", "2x2", "--image-size",
                       "56x70", "--segment-length", "4", "--workers", "0", "--device", "cpu", "--max-segments", "1"]) == 0
    cache = Cache(tmp_path / "c")
    assert cache.targets == ["roughness", "merge_cost"] and cache.settings.target_params["merge_cost"]["group"] == [2, 2]
    stored = samples(tmp_path / "c", ("roughness", "merge_cost"))
    cfg = config(dataset, tmp_path / "c", image_size=(56, 70), merge_group=(2, 2), max_segments=1)
    check_merge_costs(stored, dataset, cfg)
