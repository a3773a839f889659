"""`come-cache` on generated TartanAir-layout data with the tiny VGGT preset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from come_distill.backbones import GenericTeacher, build
from come_distill.backbones.teacher import pool_per_patch
from come_distill.cache.builder import BuildConfig, build_cache, copy_to_host
from come_distill.cache.cli import main as come_cache
from come_distill.cache.formats import read_shard
from come_distill.cache.manifest import CacheSettingsError, read_manifest
from come_distill.cache.reader import Cache
from come_distill.sources.datasets import LayoutError
from come_distill.sources.images import SegmentFrames, to_unit_float
from come_distill.sources.segments import plan_segments

from reference import patch_means, reference_file
from synthetic_cache import small_tartanair

SIZE = (112, 140)  # 8 x 10 patches


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return small_tartanair(tmp_path_factory.mktemp("tartanair"))


def config(dataset, out, **kw) -> BuildConfig:
    base = dict(data=dataset, out=out, model="vggt-tiny", layers=(2, 4), targets=("depth", "point"),
                image_size=SIZE, segment_length=4, workers=0, shard_bytes=150_000, device="cpu")
    return BuildConfig(**{**base, **kw})


def all_samples(root) -> dict[str, dict]:
    cache = Cache(root)
    fields = (*(f"l{x}" for x in cache.layers), *(f"{t}_conf" for t in cache.targets), "thumb", "meta")
    out = {}
    for split in cache.manifest["splits"]:
        for shard in cache.shards(split):
            for s in read_shard(shard.path, cache.format, fields):
                out[s["__key__"]] = {**s, "split": split}
    return out


@pytest.fixture(scope="module")
def reference_build(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("caches") / "full"
    summary = build_cache(config(dataset, out))
    return out, summary


def test_cache_holds_the_teachers_features_and_pooled_confidence(dataset, reference_build):
    out, summary = reference_build
    assert summary.complete and summary.written == 12 and not summary.skipped
    m = read_manifest(out)
    assert m["layers"] == [2, 4] and m["grid"] == [8, 10] and m["targets"] == ["depth", "point"]
    assert m["backbone"]["name"] == "vggt-tiny" and m["source"]["dataset"] == "tartanair_v1"
    samples = all_samples(out)
    assert len(samples) == 12
    splits = {}
    for key, s in samples.items():
        splits.setdefault(s["split"], set()).add(key.rsplit("/", 1)[0])
    assert not (splits["train"] & splits["val"]) and not (splits["train"] & splits["test"])  # by trajectory

    _, segments = plan_segments(config(dataset, out).segment_plan)
    seg = segments["val"][0]
    images = to_unit_float(SegmentFrames([seg], SIZE, 14)[0]["images"][None])
    teacher = build("vggt-tiny", targets=["depth", "point"])
    ref = teacher(images, layers=[2, 4], targets=["depth", "point"])
    got = samples[seg.key]
    assert got["l4"].dtype == np.float16 and got["l4"].shape == (4, 8, 10, teacher.feature_dim)
    np.testing.assert_allclose(got["l4"], ref.features[4][0].numpy(), rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(got["l2"], ref.features[2][0].numpy(), rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(got["depth_conf"], patch_means(ref.confidence["depth"][0].numpy(), 14), rtol=1e-5)
    np.testing.assert_allclose(got["point_conf"], patch_means(ref.confidence["point"][0].numpy(), 14), rtol=1e-5)
    assert got["meta"]["frames"] == [str(p) for p in seg.frames]


def test_pooling_is_the_mean_of_each_patch_as_in_the_vggt_golden():
    golden = np.load(reference_file("vggt_small_golden.npz"))
    pooled = pool_per_patch(torch.from_numpy(golden["depth_conf"]), 14)
    assert pooled.shape == (1, 3, 12, 16) and pooled.dtype == torch.float32
    np.testing.assert_allclose(pooled[0].numpy(), golden["pooled_depth_conf"], rtol=1e-5)
    conf = torch.rand(2, 3, 6, 9, generator=torch.Generator().manual_seed(0)) * 10
    pooled = pool_per_patch(conf, 3)
    for b, s, i, j in np.ndindex(2, 3, 2, 3):  # one patch at a time, by explicit slicing
        assert pooled[b, s, i, j].item() == pytest.approx(conf[b, s, 3 * i:3 * i + 3, 3 * j:3 * j + 3].mean().item())


def manifest_keys(root) -> list[str]:
    """Every segment key the manifest lists (a key listed twice appears twice)."""
    m = read_manifest(root)
    return [k for split in m["splits"].values() for shard in split["shards"] for k in shard["keys"]]


def shard_keys(root) -> list[str]:
    """Every sample key stored in the cache's shards, duplicates kept."""
    cache = Cache(root)
    return [s["__key__"] for split in cache.manifest["splits"] for shard in cache.shards(split)
            for s in read_shard(shard.path, cache.format, ("meta",))]


def test_interrupted_build_resumes_to_exactly_the_same_samples(dataset, reference_build, tmp_path):
    full, _ = reference_build
    out = tmp_path / "resumed"

    class Crash(Exception):
        pass

    def crash_after(n):
        def progress(done, total, key):
            if done >= n:
                raise Crash
        return progress

    for n in (3, 7):
        with pytest.raises(Crash):
            build_cache(config(dataset, out), crash_after(n))
        assert not any(p.name.endswith(".tmp") for p in out.iterdir())
    summary = build_cache(config(dataset, out))
    assert summary.resumed > 0 and summary.complete and summary.resumed + summary.written == 12
    a, b = all_samples(full), all_samples(out)
    assert sorted(a) == sorted(b)
    assert sorted(shard_keys(out)) == sorted(manifest_keys(out)) == sorted(a)  # 12 samples, none twice
    m = read_manifest(out)
    assert sum(s["samples"] for split in m["splits"].values() for s in split["shards"]) == 12
    for key in a:
        assert a[key]["l4"].tobytes() == b[key]["l4"].tobytes()
        assert a[key]["depth_conf"].tobytes() == b[key]["depth_conf"].tobytes()
    assert [s["sha256"] for s in read_manifest(full)["splits"]["train"]["shards"]] == [
        s["sha256"] for s in read_manifest(out)["splits"]["train"]["shards"]
    ]
    assert Cache(out).verify_all() == []
    again = build_cache(config(dataset, out))
    assert again.written == 0 and again.resumed == 12


def test_other_settings_against_an_existing_cache_are_refused(dataset, reference_build):
    full, _ = reference_build
    with pytest.raises(CacheSettingsError, match="segment_length: cache has 4, this run asks for 2"):
        build_cache(config(dataset, full, segment_length=2))


def test_ranks_write_disjoint_shards_listed_in_one_manifest(dataset, reference_build, tmp_path):
    full, _ = reference_build
    out = tmp_path / "ddp"
    for rank in (0, 1):
        build_cache(config(dataset, out, rank=rank, world_size=2))
        assert read_manifest(out)["complete"] is (rank == 1)  # one rank's half is not the whole cache
    m = read_manifest(out)
    assert m["complete"] and m["ranks"] == 2
    assert sorted(shard_keys(out)) == sorted(manifest_keys(out)) == sorted(all_samples(full))


def test_hdf5_cache_has_the_same_samples(dataset, reference_build, tmp_path):
    full, _ = reference_build
    out = tmp_path / "h5"
    build_cache(config(dataset, out, format="h5"))
    a, b = all_samples(full), all_samples(out)
    assert sorted(a) == sorted(b) == sorted(shard_keys(out))
    key = sorted(a)[0]
    assert a[key]["l2"].tobytes() == b[key]["l2"].tobytes()


def test_unreadable_images_are_skipped_and_reported_or_fatal_with_strict(dataset, tmp_path):
    data = tmp_path / "data"
    small_tartanair(data, trajectories_per_env=1, seed=1)
    frame = sorted((data / "neighborhood").rglob("*_left.png"))[5]
    frame.write_bytes(frame.read_bytes()[:100])  # truncated
    summary = build_cache(config(data, tmp_path / "c", layers=(4,), targets=("depth",)))
    assert len(summary.skipped) == 1 and frame.name in summary.skipped[0]["reason"]
    assert summary.skipped[0]["key"] == "neighborhood/Easy/P000/000004"
    assert "neighborhood/Easy/P000/000004" not in all_samples(tmp_path / "c")
    with pytest.raises(RuntimeError, match="--strict"):
        build_cache(config(data, tmp_path / "strict", layers=(4,), targets=("depth",), strict=True))


def test_bad_input_gives_clear_errors_and_writes_nothing(dataset, tmp_path):
    out = tmp_path / "never"
    with pytest.raises(ValueError, match=r"outside 1\.\.\d+"):
        build_cache(config(dataset, out, layers=(99,)))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(LayoutError, match="tartanair_v1"):
        build_cache(config(empty, out))
    with pytest.raises(ValueError, match="multiple of the patch size"):
        build_cache(config(dataset, out, image_size=(100, 140)))
    other = tmp_path / "other.pt"
    torch.save({"aggregator.camera_token": torch.zeros(1, 2, 1, 7)}, other)
    with pytest.raises(Exception, match="architecture|missing"):
        build_cache(config(dataset, out, checkpoint=str(other)))
    assert not out.exists()


def test_command_line_builds_verifies_and_reports(dataset, tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["--model", "vggt-tiny", "--layer", "4", "--data", str(dataset), "--out", str(out),
            "--image-size", "112x140", "--segment-length", "4", "--workers", "0", "--device", "cpu"]
    assert come_cache(args) == 0
    assert "segments written now" in capsys.readouterr().err
    assert come_cache(["--verify", str(out)]) == 0
    shard = Cache(out).shards("train")[0].path
    data = bytearray(shard.read_bytes())
    data[-2000] ^= 1
    shard.write_bytes(bytes(data))
    assert come_cache(["--verify", str(out)]) == 1
    assert shard.name in capsys.readouterr().err
    assert come_cache([*args[:-2], "--device", "cpu", "--layer", "40"]) == 2
    assert "outside" in capsys.readouterr().err


def _shards(out):
    return [(s["name"], s["sha256"]) for split in read_manifest(out)["splits"].values() for s in split["shards"]]


def test_a_config_file_gives_the_same_cache_as_the_flags_and_a_later_flag_overrides_it(dataset, tmp_path, capsys):
    flags = ["--model", "vggt-tiny", "--layer", "4", "--data", str(dataset), "--image-size", "112x140",
             "--segment-length", "4", "--workers", "0", "--device", "cpu", "--shard-size", "150kB",
             "--max-segments", "2"]
    config_file = tmp_path / "cache.yaml"
    config_file.write_text(f"model: vggt-tiny\nlayers: [4]\ndata: {dataset}\nimage_size: 112x140\n"
                           "segment_length: 4\nworkers: 0\ndevice: cpu\nshard_bytes: 150kB\nmax_segments: 1\n")
    assert come_cache([*flags, "--out", str(tmp_path / "flags")]) == 0
    assert come_cache(["--config", str(config_file), "--max-segments", "2", "--out", str(tmp_path / "file")]) == 0
    assert _shards(tmp_path / "file") == _shards(tmp_path / "flags")
    assert read_manifest(tmp_path / "file")["source"]["max_segments"] == 2  # the flag after --config wins
    capsys.readouterr()
    assert come_cache(["--config", str(config_file), "--out", str(tmp_path / "plan"), "--plan"]) == 0
    assert "plan: 3 segments" in capsys.readouterr().err  # the file's max_segments 1: one per split


def test_an_unknown_config_key_is_a_clear_error(tmp_path, capsys):
    config_file = tmp_path / "cache.yaml"
    config_file.write_text("layers: [4]\nshard_size_typo: 1GB\n")
    assert come_cache(["--config", str(config_file), "--data", "d", "--out", str(tmp_path / "never")]) == 2
    assert "shard_size_typo" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_a_generic_teacher_gives_the_same_cache_as_the_native_path(dataset, reference_build, tmp_path):
    full, _ = reference_build
    native = build("vggt-tiny", targets=["depth", "point"])
    generic = GenericTeacher(
        native.model, "aggregator.patch_embed.blocks", patch_size=14, num_prefix_tokens=5,
        run=lambda model, x: model(x).predictions,
        confidence={"depth": "depth_conf", "point": "world_points_conf"}, name="vggt-tiny-generic",
        default_image_size=SIZE,
    )
    out = tmp_path / "generic"
    build_cache(config(dataset, out), teacher=generic)
    a, b = all_samples(full), all_samples(out)
    assert sorted(a) == sorted(b)
    for key in a:
        for field in ("l2", "l4", "depth_conf", "point_conf"):
            np.testing.assert_array_equal(a[key][field], b[key][field])
    assert read_manifest(out)["backbone"]["name"] == "vggt-tiny-generic"


def test_copy_to_host_from_the_cpu_needs_no_waiting():
    tensors = {"features": {4: torch.randn(1, 2, 3, 3, 8)}, "confidence": {"depth": torch.rand(1, 2, 3, 3)}}
    host, ready = copy_to_host(tensors)
    assert ready is None
    assert torch.equal(host["features"][4], tensors["features"][4]) and host["confidence"]["depth"].device.type == "cpu"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_copy_to_host_from_a_gpu_lands_in_pinned_memory_after_its_event():
    tensors = {"features": {4: torch.randn(2, 8, 37, 37, 64, device="cuda")}}
    host, ready = copy_to_host(tensors)
    tensors["features"][4].mul_(0)  # queued after the copy on the same stream: the copy sees the old values
    ready.synchronize()
    assert host["features"][4].is_pinned() and host["features"][4].abs().sum() > 0
