"""`come-cache` plans before it builds: the predicted bytes match a real build; short space stops it."""

from __future__ import annotations

from collections import namedtuple
from pathlib import Path

import pytest

from come_distill.cache import plan as plan_module
from come_distill.cache.builder import BuildConfig, build_cache
from come_distill.cache.cli import main as come_cache
from come_distill.cache.formats import read_shard
from come_distill.cache.reader import Cache

from synthetic_cache import small_tartanair

ARGS = ["--model", "vggt-tiny", "--layer", "2", "4", "--target", "depth", "point", "--image-size", "112x140",
        "--segment-length", "4", "--workers", "0", "--shard-size", "150000", "--device", "cpu"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return small_tartanair(tmp_path_factory.mktemp("tartanair"))


def on_disk(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


@pytest.mark.parametrize(("fmt", "dtype"), [("wds", "float16"), ("wds", "int8"), ("h5", "float16")])
def test_the_plan_matches_the_bytes_a_real_build_writes(dataset, tmp_path, fmt, dtype):
    plans = []
    cfg = BuildConfig(data=dataset, out=tmp_path / "c", model="vggt-tiny", layers=(2, 4), targets=("depth", "point"),
                      image_size=(112, 140), segment_length=4, workers=0, shard_bytes=150_000, device="cpu",
                      format=fmt, feature_dtype=dtype)
    summary = build_cache(cfg, on_plan=plans.append)
    (plan,) = plans
    assert sum(plan.segments.values()) == summary.written and plan.frames == summary.frames
    assert plan.shards == summary.shards and plan.existing == 0 and plan.free > 0
    actual = on_disk(cfg.out)
    assert abs(plan.bytes - actual) <= 0.01 * actual, (plan.bytes, actual)  # shards, manifest and lock file


def test_come_cache_plan_prints_and_exits_before_any_teacher_work(dataset, tmp_path, capsys):
    out = tmp_path / "c"
    assert come_cache(["--data", str(dataset), "--out", str(out), *ARGS, "--plan"]) == 0
    err = capsys.readouterr().err
    assert "plan: 12 segments (train" in err and "48 frames" in err and f"free at {out}:" in err
    assert not out.exists()


def test_short_space_stops_the_build_unless_told_to_go_on(dataset, tmp_path, capsys, monkeypatch):
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(plan_module.shutil, "disk_usage", lambda path: usage(10**6, 10**6 - 1000, 1000))
    out = tmp_path / "c"
    assert come_cache(["--data", str(dataset), "--out", str(out), *ARGS]) == 2
    err = capsys.readouterr().err
    assert "SHORT" in err and "has 1,000 bytes free" in err and "--ignore-space" in err
    assert not (out / "manifest.json").exists()
    assert come_cache(["--data", str(dataset), "--out", str(out), *ARGS, "--ignore-space"]) == 0
    assert (out / "manifest.json").is_file()


def test_a_url_out_without_a_stage_is_refused_with_how_to_upload(dataset, capsys):
    assert come_cache(["--data", str(dataset), "--out", "s3://bucket/cache", *ARGS]) == 2
    err = capsys.readouterr().err
    assert "add --stage DIR" in err and "come-cache --upload DIR s3://bucket/cache" in err


def test_out_url_builds_in_the_stage_then_uploads_shards_and_the_manifest_last(dataset, tmp_path, capsys):
    url, stage = "memory://h19-upload/cache", tmp_path / "stage"
    assert come_cache(["--data", str(dataset), "--out", url, "--stage", str(stage), *ARGS]) == 0
    local, far = Cache(stage), Cache(url)
    assert far.manifest == local.manifest and not far.verify_all()
    shard = far.shards("train")[0]
    ours = [s["__key__"] for s in read_shard(shard, "wds", ("meta",))]
    assert ours == [s["__key__"] for s in read_shard(local.shards("train")[0], "wds", ("meta",))]
    assert "6 shard(s) sent, 0 already there" in capsys.readouterr().err
    assert come_cache(["--upload", str(stage), url]) == 0  # resumable: nothing is sent twice
    assert "0 shard(s) sent, 6 already there" in capsys.readouterr().err
