"""Cache writer and reader: both shard formats, manifest, resume, corruption, distribution."""

from __future__ import annotations

import errno
import json
import os
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

from come_distill.cache.formats import LazyFeatures
from come_distill.cache.formats import h5 as h5_format
from come_distill.cache.formats import read_shard
from come_distill.cache.formats import wds as wds_format
from come_distill.cache.manifest import CacheSettingsError, merge_rank_manifests, read_manifest
from come_distill.cache.reader import Cache
from come_distill.cache.schema import CacheError, CorruptShardError, quantize_int8
from come_distill.cache.stream import SegmentStream
from come_distill.cache.writer import CacheWriteError, CacheWriter
from come_distill.common.files import new_file_mode

from synthetic_cache import header, make_cache, segment

FORMATS = ["wds", "h5"]


def _samples(n, seed=0, dim=16):
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal(dim).astype(np.float32)
    return [(f"env/Easy/P{i:03d}/000000", *segment(rng, direction, 4, (4,), ("depth",))) for i in range(n)]


def _write(writer, samples, split="train"):
    for key, f, c, t in samples:
        writer.write(split, key, f, c, t, {"frames": [key]})


def _read_all(root, split="train", **kw):
    cache = Cache(root)
    return {it["key"]: it for it in SegmentStream(cache, split, 4, "depth", **kw)}


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_keeps_every_field(tmp_path, fmt):
    samples = _samples(7)
    with CacheWriter(tmp_path, header(fmt), shard_bytes=80_000) as w:
        _write(w, samples)
        w.close(complete=True)
    cache = Cache(tmp_path)
    assert cache.num_samples("train") == 7 and len(cache.shards("train")) > 1
    got = {}
    for shard in cache.shards("train"):
        for s in read_shard(shard.path, fmt, ("l4", "depth_conf", "thumb", "meta")):
            got[s["__key__"]] = s
    for key, f, c, t in samples:
        assert got[key]["l4"].dtype == np.float16
        np.testing.assert_array_equal(got[key]["l4"], f[4])
        np.testing.assert_array_equal(got[key]["depth_conf"], c["depth"])
        np.testing.assert_array_equal(got[key]["thumb"], t)
        assert got[key]["meta"] == {"frames": [key]}
    m = read_manifest(tmp_path)
    assert m["schema"] == "come-cache/1" and m["complete"] is True
    assert all(s["sha256"] and s["bytes"] > 0 for s in m["splits"]["train"]["shards"])
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir() if not p.name.startswith(".")}
    assert set(modes.values()) == {new_file_mode()}, modes  # the manifest readable as its shards are (was 0600)


@pytest.mark.parametrize("fmt", FORMATS)
def test_int8_features_round_trip_within_half_a_step(tmp_path, fmt):
    samples = _samples(3)
    samples[0][1][4][0, 0, 0] = 0  # an all-zero token: scale 0, no division by zero
    samples[0][1][4][0, 0, 1, 0] = 300  # an outlier only coarsens its own token
    with CacheWriter(tmp_path, replace(header(fmt), feature_dtype="int8")) as w:
        _write(w, samples)
        w.close(complete=True)
    shard = Cache(tmp_path).shards("train")[0]
    stored = next(read_shard(shard.path, fmt, ("l4", "l4_scale")))
    assert stored["l4"].dtype == np.int8 and stored["l4_scale"].dtype == np.float16
    assert stored["l4_scale"].shape == (4, *header().grid, 1)
    got = _read_all(tmp_path)
    for key, f, _, _ in samples:
        x = f[4].astype(np.float32)
        deq = got[key]["features"]
        assert deq.dtype == torch.float16 and deq.shape == x.shape
        absmax = np.abs(x).max(axis=-1, keepdims=True)
        bound = absmax / 254 + absmax * 2.0**-10  # half a step, plus float16 rounding of scale and value
        assert (np.abs(deq.float().numpy() - x) <= bound).all()
    assert not got[samples[0][0]]["features"][0, 0, 0].any()
    assert (np.abs(got[samples[0][0]]["features"][0, 0, 2].float().numpy() - samples[0][1][4][0, 0, 2]) < 0.03).all()
    q, scale = quantize_int8(samples[1][1][4])
    assert q.nbytes + scale.nbytes == samples[1][1][4].nbytes * (16 + 2) // (2 * 16)  # C + 2 bytes a token, not 2C


@pytest.mark.parametrize("fmt", FORMATS)
def test_same_input_gives_same_bytes(tmp_path, fmt):
    digests = []
    for run in ("a", "b"):
        with CacheWriter(tmp_path / run, header(fmt), shard_bytes=80_000) as w:
            _write(w, _samples(5))
        digests.append([s["sha256"] for s in read_manifest(tmp_path / run)["splits"]["train"]["shards"]])
    assert digests[0] == digests[1]


@pytest.mark.parametrize("fmt", FORMATS)
def test_manifest_lists_only_finished_shards_and_resume_completes(tmp_path, fmt):
    samples = _samples(9)
    w = CacheWriter(tmp_path, header(fmt), shard_bytes=80_000)
    _write(w, samples[:5])  # at least one finished shard and one open one
    finished = read_manifest(tmp_path)["splits"]["train"]["shards"]
    assert finished and sum(s["samples"] for s in finished) < 5
    assert any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
    del w  # a crash: the open shard never closes

    w = CacheWriter(tmp_path, header(fmt), shard_bytes=80_000)
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
    done = set(w.done)
    assert done == {k for s in finished for k in s["keys"]}
    _write(w, [s for s in samples if s[0] not in done])
    w.close(complete=True)
    got = _read_all(tmp_path)
    assert sorted(got) == sorted(s[0] for s in samples)

    with pytest.raises(CacheError, match="already in the cache"):
        CacheWriter(tmp_path, header(fmt)).write("train", samples[0][0], *samples[0][1:], {})


def test_other_settings_are_refused_naming_the_setting(tmp_path):
    make_cache(tmp_path, counts={"train": 2})
    with pytest.raises(CacheSettingsError, match="feature_dtype: cache has 'float16', this run asks for 'float32'"):
        CacheWriter(tmp_path, replace(header(), feature_dtype="float32"))
    with pytest.raises(CacheSettingsError, match="layers"):
        CacheWriter(tmp_path, replace(header(), layers=(4, 8)))


def _disk_full(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def _fails_on(real, wanted):
    """`real`, but ENOSPC when `wanted(path)` holds for the file it is handed (a path or a file descriptor)."""
    def call(first, *args, **kwargs):
        path = os.readlink(f"/proc/self/fd/{first}") if isinstance(first, int) else str(first)
        if wanted(os.path.basename(path)):
            _disk_full()
        return real(first, *args, **kwargs)
    return call


def _open_shard(name: str) -> bool:
    return name.startswith((".train-", ".val-", ".test-")) and name.endswith(".tmp")


# Every step of writing a shard and publishing it: sample add, shard close, fsync, rename, manifest write.
SHARD_TYPES = {"wds": wds_format.TarShardWriter, "h5": h5_format.H5ShardWriter}
SHARD_CLOSE = {"wds": (wds_format.wds.TarWriter, "close"), "h5": (h5py.File, "flush")}
WRITE_STEPS = {
    "add": lambda mp, fmt: mp.setattr(SHARD_TYPES[fmt], "add", _disk_full),
    "close": lambda mp, fmt: mp.setattr(*SHARD_CLOSE[fmt], _disk_full),
    "fsync": lambda mp, fmt: mp.setattr(os, "fsync", _fails_on(os.fsync, _open_shard)),
    "rename": lambda mp, fmt: mp.setattr(os, "replace", _fails_on(os.replace, _open_shard)),
    "manifest": lambda mp, fmt: mp.setattr(os, "fsync", _fails_on(os.fsync, lambda n: n.startswith(".manifest."))),
}


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("step", list(WRITE_STEPS))
def test_a_full_disk_at_any_write_step_is_a_cache_write_error_and_loses_nothing_finished(
    tmp_path, monkeypatch, fmt, step
):
    samples = _samples(6)  # about 36 kB each: the first shard closes after the 3rd sample, the second after the 6th
    w = CacheWriter(tmp_path, header(fmt), shard_bytes=80_000)
    _write(w, samples[:3])
    before = read_manifest(tmp_path)
    assert [s["samples"] for s in before["splits"]["train"]["shards"]] == [3]

    WRITE_STEPS[step](monkeypatch, fmt)
    with pytest.raises(CacheWriteError, match="No space left on device.*re-run the same command to resume") as err:
        _write(w, samples[3:])
    monkeypatch.undo()
    assert err.value.errno == errno.ENOSPC and isinstance(err.value.__cause__, OSError)
    assert read_manifest(tmp_path) == before  # the finished shard is still listed, nothing else
    assert not [p.name for p in tmp_path.iterdir() if _open_shard(p.name)]  # no half shard left behind
    assert Cache(tmp_path).verify_all() == []

    w = CacheWriter(tmp_path, header(fmt), shard_bytes=80_000)
    assert w.done == {s[0] for s in samples[:3]}
    _write(w, [s for s in samples if s[0] not in w.done])
    w.close(complete=True)
    got = [s["__key__"] for shard in Cache(tmp_path).shards("train") for s in read_shard(shard.path, fmt, ("meta",))]
    assert sorted(got) == sorted(s[0] for s in samples)  # each segment exactly once


@pytest.mark.parametrize("fmt", FORMATS)
def test_corrupt_shard_is_an_error_naming_the_file_or_skipped(tmp_path, fmt):
    make_cache(tmp_path, fmt, counts={"train": 12})
    shard = Cache(tmp_path).shards("train")[0]
    data = bytearray(shard.path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.path.write_bytes(bytes(data))
    with pytest.raises(CorruptShardError, match=shard.path.name):
        _read_all(tmp_path)
    with pytest.warns(UserWarning, match="skipping corrupt shard"):
        got = _read_all(tmp_path, skip_corrupt=True)
    assert 0 < len(got) == 12 - shard.samples
    assert [s.path for s, _ in Cache(tmp_path).verify_all()] == [shard.path]


def test_schema_layer_target_and_empty_split_errors(tmp_path):
    make_cache(tmp_path, counts={"train": 3, "val": 0})
    cache = Cache(tmp_path)
    with pytest.raises(CacheError, match=r"no layer 15; it holds layers \[4\]"):
        cache.check_layer(15)
    with pytest.raises(CacheError, match=r"no target 'point'; it holds targets \['depth'\]"):
        cache.check_target("point")
    with pytest.raises(CacheError, match="split 'val' .* has no segments"):
        SegmentStream(cache, "val", 4, "depth")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "schema": "come-cache/0"}))
    with pytest.raises(CacheError, match="schema 'come-cache/0'.*rebuild"):
        Cache(tmp_path)
    with pytest.raises(CacheError, match="does not exist"):
        Cache(tmp_path / "nowhere")
    with pytest.raises(CacheError, match="not a come-distill cache"):
        Cache(tmp_path.parent)


def test_non_finite_confidence_is_refused_by_the_writer_and_the_reader(tmp_path):
    key, f, c, t = _samples(1)[0]
    bad = {"depth": np.where(np.arange(c["depth"].size).reshape(c["depth"].shape) == 3, np.nan, c["depth"])}
    with CacheWriter(tmp_path / "w", header()) as w:
        with pytest.raises(CacheError, match="not finite"):
            w.write("train", key, f, bad, t, {})
    make_cache(tmp_path / "r", counts={"train": 1})
    shard = Cache(tmp_path / "r").shards("train")[0]
    sample = next(read_shard(shard.path, "wds", ("depth_conf",)))
    stream = SegmentStream(Cache(tmp_path / "r"), "train", 4, "depth", verify=False)
    with pytest.raises(CacheError, match="non-finite depth"):
        stream._to_tensors({"__key__": sample["__key__"], "l4": f[4], "depth_conf": bad["depth"]})


@pytest.mark.parametrize("shard_bytes", [20_000, 10_000_000])  # many shards / a single shard
def test_consumers_read_disjoint_parts_that_cover_the_split(tmp_path, monkeypatch, shard_bytes):
    make_cache(tmp_path, counts={"train": 24}, shard_bytes=shard_bytes)
    cache = Cache(tmp_path)
    seen = []
    for consumer in range(4):
        stream = SegmentStream(cache, "train", 4, "depth", shuffle=True, seed=3)
        monkeypatch.setattr(stream, "_consumer", lambda c=consumer: (c, 4))
        seen.append([it["key"] for it in stream])
    flat = [k for part in seen for k in part]
    assert len(flat) == len(set(flat)) == 24
    assert all(part for part in seen)


def test_shuffle_is_seeded_and_changes_with_the_epoch(tmp_path):
    make_cache(tmp_path, counts={"train": 24}, shard_bytes=20_000)
    cache = Cache(tmp_path)

    def order(seed, epoch):
        stream = SegmentStream(cache, "train", 4, "depth", shuffle=True, seed=seed)
        stream.set_epoch(epoch)
        return [it["key"] for it in stream]

    assert order(1, 0) == order(1, 0)
    assert order(1, 0) != order(1, 1)
    assert sorted(order(1, 0)) == sorted(order(2, 0))


def test_endless_stream_repeats(tmp_path):
    make_cache(tmp_path, counts={"train": 3})
    stream = iter(SegmentStream(Cache(tmp_path), "train", 4, "depth", repeat=True))
    keys = [next(stream)["key"] for _ in range(7)]
    assert len(set(keys)) == 3
    assert isinstance(next(stream)["features"], torch.Tensor)


def test_rank_manifests_merge_into_one(tmp_path):
    samples = _samples(6)
    for rank in (0, 1):
        with CacheWriter(tmp_path, header(), shard_bytes=80_000, rank=rank, world_size=2) as w:
            _write(w, samples[rank::2])
            w.close(complete=True)
    merged = merge_rank_manifests(tmp_path)
    assert merged["complete"] is True
    names = [s["name"] for s in merged["splits"]["train"]["shards"]]
    assert any("-r000-" in n for n in names) and any("-r001-" in n for n in names)
    assert sorted(_read_all(tmp_path)) == sorted(s[0] for s in samples)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("dtype", ["float16", "int8"])
def test_shard_frames_read_exactly_the_frames_asked_for(tmp_path, fmt, dtype):
    root = make_cache(tmp_path / "c", fmt, counts={"train": 3}, segment_length=6, feature_dtype=dtype)
    shard = Cache(root).shards("train")[0]
    eager = list(read_shard(shard.path, fmt, ("l4",)))
    lazy = list(read_shard(shard.path, fmt, ("l4", "depth_conf"), lazy=("l4",)))
    assert [s["__key__"] for s in lazy] == [s["__key__"] for s in eager]
    for full, sample in zip(eager, lazy):
        frames = sample["l4"]
        assert isinstance(frames, LazyFeatures) and frames.shape == full["l4"].shape and frames.dtype == full["l4"].dtype
        assert isinstance(sample["depth_conf"], np.ndarray)  # only the lazy field is left in the shard
        for order in ([0, 1, 2, 3, 4, 5], [2, 3, 4], [5, 0, 3, 4, 1], [4], []):
            got = frames.read(torch.tensor(order, dtype=torch.long))
            assert np.array_equal(got.numpy(), full["l4"][order])
        assert np.array_equal(frames.read().numpy(), full["l4"])


def test_shard_frames_of_a_shard_cut_short_are_an_error(tmp_path):
    root = make_cache(tmp_path / "c", "wds", counts={"train": 1}, segment_length=4)
    shard = Cache(root).shards("train")[0]
    frames = next(read_shard(shard.path, "wds", ("l4",), lazy=("l4",)))["l4"]
    with open(shard.path, "r+b") as f:
        f.truncate(frames.where + 100)
    with pytest.raises(CacheError, match="ends inside the l4 array"):
        frames.read()


def test_lazy_features_of_an_int8_cache_need_dequantize_off(tmp_path):
    cache = Cache(make_cache(tmp_path / "c", counts={"train": 2}, feature_dtype="int8"))
    with pytest.raises(ValueError, match="dequantize=False"):
        SegmentStream(cache, "train", 4, "depth", lazy_features=True)
