"""Hostile inputs to `come-cache`: link loops, damaged resumes, two writers, empty results, a full disk, bad flags."""

from __future__ import annotations

import fcntl
import json
import os
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from come_distill.cache import builder
from come_distill.cache.builder import BuildConfig, build_cache, default_workers
from come_distill.cache.cli import _parser
from come_distill.cache.cli import main as come_cache
from come_distill.cache.formats import read_shard
from come_distill.cache.lock import BUILD_LOCK, CacheLockedError, build_lock
from come_distill.cache.manifest import read_manifest
from come_distill.cache.reader import Cache
from come_distill.cache.writer import CacheWriteError, CacheWriter
from come_distill.common.errors import DEBUG_ENV

from synthetic_cache import header, segment, small_tartanair

FLAGS = ["--model", "vggt-tiny", "--layer", "4", "--image-size", "112x112", "--segment-length", "4",
         "--workers", "0", "--device", "cpu"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return small_tartanair(tmp_path_factory.mktemp("tartanair"), trajectories_per_env=1)


def config(data: Path, out: Path, **kw) -> BuildConfig:
    base = dict(data=data, out=out, model="vggt-tiny", layers=(4,), image_size=(112, 112), segment_length=4,
                workers=0, device="cpu", shard_bytes=40_000)
    return BuildConfig(**{**base, **kw})


def stored(root: Path) -> dict[str, bytes]:
    """Every cached sample's features and confidence by key."""
    cache = Cache(root)
    return {s["__key__"]: s["l4"].tobytes() + s["depth_conf"].tobytes()
            for split in cache.manifest["splits"] for shard in cache.shards(split)
            for s in read_shard(shard.path, cache.format, ("l4", "depth_conf"))}


def frames(folder: Path, n: int = 4) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(len(str(folder)))
    for i in range(n):
        Image.fromarray(rng.integers(0, 255, (112, 112, 3), dtype=np.uint8)).save(folder / f"{i:06d}.png")


def test_the_issues_symlink_loop_caches_the_trajectory_once(tmp_path, capsys):
    frames(tmp_path / "loop" / "seq")
    (tmp_path / "loop" / "self").symlink_to("../loop")
    out = tmp_path / "cache"
    assert come_cache([*FLAGS, "--data", str(tmp_path / "loop"), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "not read twice" in err and "self" in err
    keys = [k for split in read_manifest(out)["splits"].values() for s in split["shards"] for k in s["keys"]]
    assert keys == ["folders/-/seq/000000"]


def test_resume_rebuilds_a_deleted_or_damaged_listed_shard(dataset, tmp_path):
    out = tmp_path / "c"
    first = build_cache(config(dataset, out))
    expected = stored(out)
    shards = [s["name"] for split in read_manifest(out)["splits"].values() for s in split["shards"]]
    assert first.complete and len(shards) >= 3
    (out / shards[0]).unlink()  # the issue's repro
    damaged = bytearray((out / shards[1]).read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF  # same size: only the sha256 sees it
    (out / shards[1]).write_bytes(bytes(damaged))

    again = build_cache(config(dataset, out))
    assert again.complete and again.written > 0 and again.resumed + again.written == first.written
    assert len(again.repaired) == 2
    assert shards[0] in again.repaired[0] and "missing" in again.repaired[0]
    assert shards[1] in again.repaired[1] and "sha256" in again.repaired[1]
    assert stored(out) == expected and Cache(out).verify_all() == []
    assert build_cache(config(dataset, out)).repaired == []  # nothing left to repair


def test_a_truncated_listed_shard_is_rebuilt_and_the_summary_says_so(dataset, tmp_path, capsys):
    out = tmp_path / "c"
    args = [*FLAGS, "--shard-size", "40KB", "--data", str(dataset), "--out", str(out)]
    assert come_cache(args) == 0
    shard = read_manifest(out)["splits"]["train"]["shards"][0]
    with open(out / shard["name"], "r+b") as f:
        f.truncate(shard["bytes"] // 2)
    capsys.readouterr()
    assert come_cache(["--verify", str(out)]) == 1
    assert "re-run the same come-cache command: it rebuilds" in " ".join(capsys.readouterr().err.split())  # rich wraps
    assert come_cache(args) == 0
    err = capsys.readouterr().err
    assert f"rebuilt shard {shard['name']}" in err and "the manifest lists" in err
    assert Cache(out).verify_all() == []


def test_a_second_writer_is_refused_naming_the_holder(dataset, tmp_path, capsys):
    out = tmp_path / "c"
    with build_lock(out):
        with pytest.raises(CacheLockedError, match=rf"process {os.getpid()} on host {socket.gethostname()}"):
            build_cache(config(dataset, out))
        assert come_cache([*FLAGS, "--data", str(dataset), "--out", str(out)]) == 2
        assert f"being built by process {os.getpid()}" in capsys.readouterr().err
        assert not list(out.glob("*.tar"))  # the refused build wrote nothing
    assert build_cache(config(dataset, out)).complete  # the lock went with its holder


def test_a_second_build_process_is_refused_while_the_first_runs(dataset, tmp_path):
    out = tmp_path / "c"
    holder = subprocess.Popen(
        ["python3", "-c", "import sys, time\nfrom come_distill.cache.lock import build_lock\n"
         "with build_lock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(60)\n", str(out)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(CacheLockedError, match=rf"process {holder.pid} on host"):
            build_cache(config(dataset, out))
    finally:
        holder.kill()
        holder.wait()
    assert build_cache(config(dataset, out)).complete  # a killed holder leaves no stale lock


def test_a_stale_lock_file_of_a_dead_process_is_taken_over_or_explained(dataset, tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()  # its PID is no longer running
    out = tmp_path / "c"
    out.mkdir()
    info = json.dumps({"pid": dead.pid, "host": socket.gethostname(), "since": "then"})
    (out / BUILD_LOCK).write_text(info)  # left by a killed build: nobody holds the flock
    assert build_cache(config(dataset, tmp_path / "c", max_segments=1)).complete
    # the flock held by someone whose file names a dead PID: a leftover child of a killed build
    with open(out / BUILD_LOCK, "r+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.seek(0)
        f.truncate()
        f.write(info)
        f.flush()
        with pytest.raises(CacheLockedError, match=f"process {dead.pid} is no longer running.*end that process"):
            build_cache(config(dataset, out))


def test_segments_longer_than_every_trajectory_are_an_error_before_anything_is_written(dataset, tmp_path, capsys):
    out = tmp_path / "never"
    args = [*FLAGS, "--data", str(dataset), "--out", str(out)]
    args[args.index("--segment-length") + 1] = "9"  # the trajectories have 8 frames
    assert come_cache(args) == 2
    err = capsys.readouterr().err
    assert "no segments" in err and "longest" in err and "has 8" in err and "Traceback" not in err
    assert not out.exists()


def test_every_frame_unreadable_is_an_error_and_not_complete(tmp_path, capsys):
    data = tmp_path / "data"
    frames(data / "seq")
    for path in (data / "seq").iterdir():
        path.write_bytes(b"not a png")
    out = tmp_path / "c"
    assert come_cache([*FLAGS, "--data", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no segment could be cached: all 1 were skipped" in err and "cannot read image" in err
    assert read_manifest(out)["complete"] is False


@pytest.fixture
def tmpfs(tmp_path):
    """A real 3 MB tmpfs (needs root and a kernel that lets this container mount)."""
    mount = tmp_path / "tmpfs"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)],
                                           capture_output=True).returncode:
        pytest.skip("mounting a tmpfs is not permitted here")
    yield mount
    subprocess.run(["umount", "--lazy", str(mount)], check=True)  # lazy: a file HDF5 failed to close may stay open


@pytest.mark.parametrize("fmt", ["wds", "h5"])
def test_a_full_disk_shows_the_documented_message_on_a_real_tmpfs(tmpfs, fmt, capfd):
    rng = np.random.default_rng(0)
    direction = rng.standard_normal(16).astype(np.float32)
    writer = CacheWriter(tmpfs / "cache", header(fmt), shard_bytes=400_000)
    with pytest.raises(CacheWriteError, match=r"No space left on device\. The cache is intact with \d+ finished "
                       r"shard\(s\).*re-run the same command to resume") as err:
        for i in range(200):  # about 7 MB: the disk fills during a shard
            writer.write("train", f"env/Easy/P{i:03d}/000000", *segment(rng, direction, 4, (4,), ("depth",)), {})
    assert "Traceback" not in str(err.value)
    assert "Traceback" not in capfd.readouterr().err  # h5py prints none for the datasets it frees
    listed = read_manifest(tmpfs / "cache")["splits"]["train"]["shards"]
    assert listed and Cache(tmpfs / "cache").verify_all() == []  # the finished shards are intact
    assert not list((tmpfs / "cache").glob(".*.tmp"))  # the broken shard is gone


def test_bad_counts_are_refused_before_out_is_created(dataset, tmp_path, capsys):
    out = tmp_path / "never"
    for flag, value in (("--batch-size", "0"), ("--workers", "-1"), ("--segment-length", "0")):
        assert come_cache([*FLAGS, flag, value, "--data", str(dataset), "--out", str(out)]) == 2
        assert "must be at least" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--batch-size must be at least 1"):
        build_cache(config(dataset, out, batch_size=0))
    with pytest.raises(ValueError, match="image size 0x0 is not a positive multiple"):
        build_cache(config(dataset, out, image_size=(0, 0)))
    with pytest.raises(ValueError, match="--layer 4 4 names one more than once"):
        build_cache(config(dataset, out, layers=(4, 4)))
    assert not out.exists()


def test_a_read_only_out_fails_before_the_teacher_is_built(dataset, tmp_path, monkeypatch, capsys):
    mount = tmp_path / "ro"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(mount)],
                                           capture_output=True).returncode:
        pytest.skip("mounting a read-only tmpfs is not permitted here")
    try:
        def no_teacher(*args, **kwargs):
            raise AssertionError("the teacher was built before --out was checked")

        monkeypatch.setattr(builder, "build_teacher", no_teacher)
        assert come_cache([*FLAGS, "--data", str(dataset), "--out", str(mount / "cache")]) == 2
        err = capsys.readouterr().err
        assert "is not writable" in err and "Traceback" not in err
    finally:
        subprocess.run(["umount", str(mount)], check=True)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_device_cuda_without_cuda_is_a_message(dataset, tmp_path, capsys):
    args = [*FLAGS, "--data", str(dataset), "--out", str(tmp_path / "c")]
    args[args.index("--device") + 1] = "cuda"
    assert come_cache(args) == 2
    err = capsys.readouterr().err
    assert "no CUDA GPU; use --device cpu" in err and "Traceback" not in err and "AssertionError" not in err


def test_a_text_file_as_checkpoint_is_one_message_and_debug_shows_the_traceback(dataset, tmp_path, capsys,
                                                                                monkeypatch):
    text = tmp_path / "weights.pt"
    text.write_text("these are not weights\n")
    args = [*FLAGS, "--checkpoint", str(text), "--data", str(dataset), "--out", str(tmp_path / "c")]
    assert come_cache(args) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()[-2:]  # after the progress bar: the message and how to get the traceback
    assert lines[0].startswith(f"come-cache: error: cannot read checkpoint {text}") and "--debug" in lines[1]
    assert "point --checkpoint at the released model.safetensors" in lines[0]  # what to do, not only what failed
    assert "Traceback" not in err
    with pytest.raises(Exception, match="cannot read checkpoint"):
        come_cache([*args, "--debug"])
    monkeypatch.setenv(DEBUG_ENV, "1")
    with pytest.raises(Exception, match="cannot read checkpoint"):
        come_cache(args)


def test_default_workers_never_exceed_the_usable_cpus(monkeypatch):
    assert _parser().get_default("workers") <= len(os.sched_getaffinity(0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert default_workers() == 1 and BuildConfig(data=Path("d"), out=Path("o")).workers == 1


def test_folders_whose_keys_clash_after_the_dot_rule_are_refused_before_any_work(tmp_path, capsys):
    for name in ("seq.1", "seq_1"):
        frames(tmp_path / "data" / name)
    out = tmp_path / "never"
    assert come_cache([*FLAGS, "--data", str(tmp_path / "data"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "folders/-/seq_1/000000" in err and "differ only by '.' and '_'" in err
    assert not out.exists()


def test_a_full_disk_at_the_closing_manifest_write_is_the_documented_message(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    direction = rng.standard_normal(16).astype(np.float32)
    writer = CacheWriter(tmp_path, header(), shard_bytes=10**9)  # one shard, finished by close()
    for i in range(2):
        writer.write("train", f"env/Easy/P{i:03d}/000000", *segment(rng, direction, 4, (4,), ("depth",)), {})
    real, manifests = os.replace, []

    def disk_full_at_the_last_manifest(src, dst):
        if str(dst).endswith("manifest.json"):
            manifests.append(dst)
            if len(manifests) == 2:  # the shard's manifest went through; the one marking the build complete fails
                raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", disk_full_at_the_last_manifest)
    with pytest.raises(CacheWriteError, match=r"writing manifest\.json .*No space left on device\. The cache is "
                       r"intact with 1 finished shard"):
        writer.close(complete=True)
    monkeypatch.undo()
    assert read_manifest(tmp_path)["complete"] is False and len(stored(tmp_path)) == 2
    assert CacheWriter(tmp_path, header(), shard_bytes=10**9).done == {f"env/Easy/P{i:03d}/000000" for i in range(2)}


def test_a_single_build_and_a_distributed_one_exclude_each_other(tmp_path):
    out = tmp_path / "c"
    with build_lock(out, rank=0):
        with build_lock(out, rank=1):  # the ranks of one distributed build run together
            with pytest.raises(CacheLockedError, match=rf"process {os.getpid()} on host .*; process {os.getpid()}"):
                with build_lock(out):
                    pass
        with pytest.raises(CacheLockedError, match=rf"being built by process {os.getpid()}"):
            with build_lock(out, rank=0):  # a second process of one rank
                pass
    with build_lock(out):
        with pytest.raises(CacheLockedError, match=rf"being built by process {os.getpid()}"):
            with build_lock(out, rank=1):
                pass
